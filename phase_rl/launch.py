"""What ``python -m phase_rl.train`` does before Hydra runs a job.

- ``--help`` / ``-h``: the experiments, the stages and the config groups, one line each,
  read from phase_rl/conf and the stage functions' docstrings (nothing is imported for it).
- The user's overrides are checked first: their grammar, the experiment and group options
  named, the stages named on the command line (all before torch loads), then the whole
  config composed as Hydra composes it and the checks a run does before it writes anything.
  A mistake is one ``error: ...`` line on stderr, exit status 2, and no run directory.

Sweeps (``-m``) and Hydra's own flags (``--cfg``, ``--info``, ...) go to Hydra unchecked:
Hydra composes every job of a sweep before it launches any.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import importlib.util
import re
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from phase_rl.cli import CONF_DIR, HELP_FLAGS, plain_doc, show
from phase_rl.errors import PhaseRLError

#: Hydra's own flags: with one of them the command line goes to Hydra unchecked.
HYDRA_FLAGS = (
    "-m", "--multirun", "-c", "--cfg", "-i", "--info", "-p", "--package", "--resolve", "--hydra-help",
    "--version", "-sc", "--shell-completion", "-cp", "--config-path", "-cn", "--config-name",
    "-cd", "--config-dir", "--experimental-rerun",
)  # fmt: skip
USAGE = "usage: python -m phase_rl.train [+experiment=NAME] [key=value ...] (--help lists experiments and stages)"


# --------------------------------------------------------------------------- what there is


def _first_sentence(text: str) -> str:
    """The first sentence of a paragraph (up to '. ' or a ':' that ends a line), on one line."""
    match = re.search(r"\.(?=\s|$)|:(?=\n|$)", text)
    return " ".join((text[: match.start() + (match.group() == ".")] if match else text).split())


def _shorten(text: str, limit: int = 100) -> str:
    """``text`` cut at its last ``, ``/``; ``/``: `` outside parentheses before ``limit`` characters."""
    if len(text) <= limit:
        return text
    depth, cut = 0, None
    for i, char in enumerate(text[:limit]):
        depth += {"(": 1, ")": -1}.get(char, 0)
        if depth == 0 and char in ",;:" and text[i + 1 : i + 2] == " " and i > 30:
            cut = i
    return text[:cut] if cut else text[: text.rfind(" ", 0, limit)] + " ..."


def experiments(conf_dir: str = CONF_DIR) -> dict[str, str]:
    """``{name: one line}`` of the experiments, from the first comment paragraph of each YAML."""
    out = {}
    for path in sorted((Path(conf_dir) / "experiment").glob("*.yaml")):
        paragraph = []
        for line in path.read_text().splitlines():
            if not line.startswith("#") or line.startswith("#  ") or line.strip() == "#":
                if paragraph:
                    break
                continue
            if not line.startswith("# @package"):
                paragraph.append(line[1:].strip())
        out[path.stem] = _shorten(_first_sentence("\n".join(paragraph))) or "(no description)"
    return out


def groups(conf_dir: str = CONF_DIR) -> dict[str, list[str]]:
    """``{group: options}`` of the config groups (``hydra/launcher`` included, experiments not)."""
    root = Path(conf_dir)
    out: dict[str, list[str]] = {}
    for path in sorted(root.rglob("*.yaml")):
        group = path.parent.relative_to(root).as_posix()
        if group not in (".", "experiment"):
            out.setdefault(group, []).append(path.stem)
    return out


def _docstring_line(module: str, function: str) -> str:
    """The first line of a function's docstring, else of its module's, read from the source."""
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        return ""
    tree = ast.parse(Path(spec.origin).read_text())
    functions = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == function]
    for node in [*functions, tree]:
        doc = ast.get_docstring(node)
        if doc:
            return _shorten(_first_sentence(doc.split("\n\n")[0]).replace("``", ""))
    return ""


def stage_lines(stages: Mapping[str, str]) -> dict[str, str]:
    """``{stage: one line}`` from ``module:function`` entries (nothing imported)."""
    return {name: _docstring_line(*target.split(":")) for name, target in stages.items()}


def _defaults(conf_dir: str) -> dict[str, str]:
    from omegaconf import OmegaConf

    out = {}
    for entry in OmegaConf.load(Path(conf_dir) / "config.yaml").get("defaults", []):
        if not isinstance(entry, str):
            out.update({str(k): str(v) for k, v in entry.items()})
    return out


def help_text(stages: Mapping[str, str], doc: str, conf_dir: str = CONF_DIR) -> str:
    lines = [plain_doc(doc), "", "experiments (+experiment=NAME):"]
    table = experiments(conf_dir)
    width = max(map(len, [*table, *stages]))
    lines += [f"  {name:<{width}}  {line}" for name, line in table.items()]
    lines += ["", "stages (stages=[a,b,...]: run in the order listed, in one run directory):"]
    lines += [f"  {name:<{width}}  {line}" for name, line in stage_lines(stages).items()]
    lines += ["", "config groups (GROUP=OPTION; the default marked *):"]
    defaults = _defaults(conf_dir)
    for group, options in groups(conf_dir).items():
        shown = ", ".join(o + ("*" if defaults.get(group) == o else "") for o in options)
        lines.append(f"  {group:<{width}}  {shown}")
    lines += [
        "",
        "every key with its value: python -m phase_rl.train [+experiment=NAME] [key=value ...] --cfg job",
        "Hydra's own help (its flags, -m sweeps, launchers): python -m phase_rl.train --hydra-help",
        "",
        "examples:",
        "  python -m phase_rl.train +experiment=ci_smoke",
        "  python -m phase_rl.train +experiment=estimator_eval data.source=FILE data.marker=NAME",
        "  python -m phase_rl.train -m +experiment=estimator seed=0,1,2",
    ]
    return "\n".join(lines)


# --------------------------------------------------------------------------- checks before Hydra


def _first_line(text: str) -> str:
    lines = [line.strip() for line in str(text).splitlines() if line.strip()]
    return lines[0] if lines else ""


def _check_option(line: str, group: str, value: Any, conf_dir: str) -> None:
    if group.startswith("hydra"):  # Hydra's own groups have options in its plugins too (joblib, submitit)
        return
    options = groups(conf_dir).get(group) if group != "experiment" else list(experiments(conf_dir))
    if options is None or not isinstance(value, str) or value in options:
        return
    close = difflib.get_close_matches(value, options, n=2)
    hint = f"did you mean {' or '.join(close)}? " if close else ""
    raise PhaseRLError(f"{line}: no {group} {value!r}; {hint}known: {', '.join(options)}")


def check_overrides(overrides: Sequence[str], stages: Mapping[str, str], conf_dir: str = CONF_DIR) -> None:
    """What needs no schema (and no torch): the grammar, sweeps without ``-m``, the experiment
    and group options named, the stages named on the command line."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except OverrideParseException as error:
        raise PhaseRLError(f"{error.override}: {_first_line(error.message)} (Hydra's override grammar)") from None
    for override in parsed:
        line, key = override.input_line, override.key_or_group
        if override.is_sweep_override():
            raise PhaseRLError(f"{line}: several values are a sweep: add -m; [a,b] is a list, quotes make a string")
        if override.is_delete():
            continue
        _check_option(line, key, override.value(), conf_dir)
        if key == "stages" and isinstance(override.value(), list):
            unknown = [str(s) for s in override.value() if str(s) not in stages]
            if unknown:
                raise PhaseRLError(f"stages: unknown stage {unknown[0]!r}; known: {', '.join(stages)}")


def _compose_error(error: Exception) -> str:
    """One line for an error of Hydra's compose, naming the override or key."""
    from hydra.errors import MissingConfigException, OverrideParseException
    from omegaconf.errors import OmegaConfBaseException

    if isinstance(error, OverrideParseException):
        return f"{error.override}: {_first_line(error.message)}"
    if isinstance(error, MissingConfigException) and error.missing_cfg_file:
        group, _, option = error.missing_cfg_file.rpartition("/")
        known = f"; known: {', '.join(error.options)}" if error.options else ""
        return f"{group}={option}: no such {group or 'config'}{known}"
    cause = error.__cause__
    if isinstance(cause, OmegaConfBaseException) and getattr(cause, "full_key", None):
        message = _first_line(getattr(cause, "msg", None) or str(cause))
        fields = [f.name for f in dataclasses.fields(cause.object_type)] if dataclasses.is_dataclass(
            getattr(cause, "object_type", None)
        ) else []
        close = difflib.get_close_matches(str(cause.key), fields, n=2) if cause.key not in fields else []
        return f"{cause.full_key}: {message}" + (f"; did you mean {' or '.join(close)}?" if close else "")
    return _first_line(error) or type(error).__name__


def compose(overrides: Sequence[str], conf_dir: str = CONF_DIR):
    """The root config as Hydra composes it for a run (the schemas registered), or one line."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    import phase_rl.config  # noqa: F401  (registers the schemas: imports torch)

    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(conf_dir, version_base="1.3"):
            return hydra_compose("config", overrides=list(overrides))
    except PhaseRLError:
        raise
    except Exception as error:  # noqa: BLE001 - Hydra's and OmegaConf's, said in one line
        raise PhaseRLError(_compose_error(error)) from None
    finally:
        GlobalHydra.instance().clear()


def precheck(argv: Sequence[str], stages: Mapping[str, str], check: Callable[[Any], object]) -> None:
    """Refuse a command line that would fail, before Hydra makes a run directory."""
    if any(arg in HYDRA_FLAGS or arg.split("=")[0] in HYDRA_FLAGS for arg in argv):
        return
    flags = [arg for arg in argv if arg.startswith("-")]
    if flags:
        raise PhaseRLError(f"{flags[0]}: not an option of train; {USAGE}")
    check_overrides(argv, stages)
    cfg = compose(argv)
    from omegaconf.errors import OmegaConfBaseException

    try:
        check(cfg)  # the stages of an experiment too, before their modules load
    except OmegaConfBaseException as error:  # a schema's own check, e.g. a value still missing (???)
        raise PhaseRLError(f"{getattr(error, 'full_key', None) or 'config'}: {_first_line(error)}") from None


def main(
    argv: Sequence[str] | None,
    *,
    doc: str,
    stages: Mapping[str, str],
    check: Callable[[Any], object],
    job: Callable[[Any], None],
) -> int:
    """``--help``; or the checks, then ``job`` run by Hydra (``@hydra.main``) on the same argv."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(arg in HELP_FLAGS for arg in argv):
        return show(help_text(stages, doc))
    try:
        precheck(argv, stages, check)
    except PhaseRLError as error:
        print(f"error: {' '.join(str(error).split())}", file=sys.stderr)
        return 2
    import hydra

    import phase_rl.config  # noqa: F401  (registers the schemas; -m and Hydra's flags come here unchecked)

    saved = sys.argv
    sys.argv = [saved[0], *argv]
    try:
        hydra.main(version_base="1.3", config_path=CONF_DIR, config_name="config")(job)()
    finally:
        sys.argv = saved
    return 0
