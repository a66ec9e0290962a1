"""Hydra discovers this plugin (the ``hydra_plugins`` namespace) when it starts: importing it
registers phase_rl's config schemas in the ConfigStore, so Hydra's compose API needs nothing
but ``initialize_config_dir(phase_rl.conf.CONF_DIR)`` (or ``initialize_config_module("phase_rl.conf")``),
while ``import phase_rl`` itself stays light (no Hydra, no torch)."""

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

import phase_rl.config  # noqa: F401 (registers the schemas)


class PhaseRLSchemas(SearchPathPlugin):
    """Registers the schemas (above); leaves every app's search path as it is."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        return None
