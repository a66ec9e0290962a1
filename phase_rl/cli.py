"""The command line shared by the ``key=value`` commands (estimate, stream, export, report).

One parser of ``key=value`` arguments onto a command's config dataclass, one ``--help``
generated from that dataclass (every key with its type, default and the one-line meaning
its field declares through :func:`option`, so the help cannot drift from the code), and
the checks of paths a command does before any work: the input is a readable file, the
output can be written, an optional extra is installed.

This module is low level on purpose: it imports only the standard library, omegaconf and
:mod:`phase_rl.errors`, so that a user's mistake is reported before numpy or torch load.
"""

from __future__ import annotations

import dataclasses
import difflib
import importlib.util
import os
import re
import signal
import sys
import tempfile
import threading
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import MISSING, dataclass
from pathlib import Path
from typing import Any, TextIO

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from phase_rl.conf import CONF_DIR
from phase_rl.errors import PhaseRLError, run_command

HELP_FLAGS = ("-h", "--help")
#: The package's Hydra config directory (phase_rl/conf, shipped inside the wheel); phase_rl.config
#: re-exports it with the schemas.
REQUIRED = "???"  # OmegaConf's mark of a value that must be given
_KEY_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")


def option(default: Any, help: str) -> Any:
    """A config dataclass field with its one-line meaning (shown by ``--help``)."""
    return dataclasses.field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class Key:
    """One ``key=value`` of a command: dotted name, type, default and meaning."""

    name: str
    type: Any
    default: Any
    help: str

    @property
    def required(self) -> bool:
        return self.default == REQUIRED

    @property
    def is_str(self) -> bool:
        """A string (or null) value, taken as typed: no YAML parsing (``metrics=*`` stays ``*``)."""
        args = typing.get_args(self.type) if _is_union(self.type) else (self.type,)
        return [a for a in args if a is not type(None)] == [str]


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def keys(schema: type, prefix: str = "") -> list[Key]:
    """The leaf keys of a config dataclass, nested dataclasses flattened into dotted names."""
    hints = typing.get_type_hints(schema)
    out: list[Key] = []
    for f in dataclasses.fields(schema):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out += keys(tp, f"{prefix}{f.name}.")
            continue
        default = f.default if f.default is not MISSING else f.default_factory()  # type: ignore[misc]
        out.append(Key(f"{prefix}{f.name}", tp, default, f.metadata.get("help", "")))
    return out


def _groups(schema: type, prefix: str = "") -> set[str]:
    hints = typing.get_type_hints(schema)
    out: set[str] = set()
    for f in dataclasses.fields(schema):
        if dataclasses.is_dataclass(hints[f.name]):
            out.add(prefix + f.name)
            out |= _groups(hints[f.name], f"{prefix}{f.name}.")
    return out


def type_name(tp: Any) -> str:
    """``int|null``, ``list[str]``, ``bool``: a type as a user writes its values."""
    if tp is type(None):
        return "null"
    if _is_union(tp):
        return "|".join(type_name(a) for a in typing.get_args(tp))
    if typing.get_origin(tp) is not None:
        args = ",".join(type_name(a) for a in typing.get_args(tp))
        return f"{typing.get_origin(tp).__name__}[{args}]"
    return getattr(tp, "__name__", str(tp))


def show_value(value: Any) -> str:
    """A default as it would be typed on the command line."""
    if value == REQUIRED:
        return "(required)"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(show_value(v) for v in value) + "]"
    return str(value)


@dataclass(frozen=True)
class Command:
    """A ``python -m phase_rl.<name>`` command: its usage text, config and examples."""

    name: str
    doc: str  # the module docstring: what it does, its usage lines
    schema: type
    examples: Sequence[str] = ()
    positional: str | None = None  # a key that may also be given bare (report's DIR)

    @property
    def program(self) -> str:
        return f"python -m phase_rl.{self.name}"

    @property
    def usage(self) -> str:
        """The first usage line of the docstring (``python -m ...``)."""
        for line in self.doc.splitlines():
            if line.strip().startswith(self.program):
                return "usage: " + " ".join(line.split())
        return f"usage: {self.program} key=value ..."


def plain_doc(doc: str) -> str:
    """The docstring as plain text: Sphinx roles and double backquotes dropped."""
    doc = re.sub(r":[a-z]+:`~?([^`]+)`", r"\1", doc)
    return doc.replace("``", "").strip("\n")


def help_text(command: Command) -> str:
    """``--help``: the module's usage text, every key (type, default, meaning), examples."""
    table = keys(command.schema)
    width = max(len(k.name) for k in table)
    type_width = max(len(type_name(k.type)) for k in table)
    default_width = min(max(len(show_value(k.default)) for k in table), 12)
    lines = [plain_doc(command.doc), "", "keys (key=value; nested keys with a dot, e.g. a.b=1; null for none):"]
    for k in table:
        lines.append(
            f"  {k.name:<{width}}  {type_name(k.type):<{type_width}}  {show_value(k.default):<{default_width}}  {k.help}".rstrip()
        )
    if command.positional:
        lines.append(f"  ({command.positional.upper()} may also be given bare, without {command.positional}=)")
    lines += ["", "examples:", *(f"  {example}" for example in command.examples)]
    return "\n".join(lines)


def wants_help(argv: Sequence[str]) -> bool:
    return any(arg in HELP_FLAGS for arg in argv)


def _unknown_key(command: Command, key: str, known: list[str]) -> PhaseRLError:
    close = difflib.get_close_matches(key, known, n=2, cutoff=0.6)
    hint = f"did you mean {' or '.join(close)}? " if close else ""
    return PhaseRLError(f"{key}: not a key of {command.name}; {hint}{command.program} --help lists them")


def _set(cfg: Any, table: dict[str, Key], key: str, value: str) -> Any:
    if key in table and table[key].is_str:  # as typed: '*' or 'on' are strings, not YAML
        OmegaConf.update(cfg, key, None if value == "null" else value)
        return cfg
    try:
        parsed = OmegaConf.from_dotlist([f"{key}={value}"])
    except OmegaConfBaseException:
        raise
    except Exception as error:  # noqa: BLE001 - the YAML parser's (yaml.YAMLError): not a value
        problem = getattr(error, "problem", None) or _first_line(str(error))
        raise PhaseRLError(f"{key}={value}: not a value ({problem}); quote it or see --help") from None
    return OmegaConf.merge(cfg, parsed)


def _first_line(text: str) -> str:
    return next((line.strip() for line in text.splitlines() if line.strip()), "")


def _split(command: Command, argv: Sequence[str]) -> tuple[list[tuple[str, str]], list[str]]:
    """``(key, value)`` pairs and the bare arguments (the positional one, if the command has one)."""
    pairs, bare = [], []
    for arg in argv:
        key, eq, value = arg.partition("=")
        if eq and _KEY_RE.match(key) and not (command.positional and os.path.isdir(arg)):
            pairs.append((key, value))
        elif command.positional:
            bare.append(arg)
        else:
            raise PhaseRLError(f"{arg!r}: expected key=value; {command.usage} ({command.program} --help)")
    if len(bare) > 1:
        raise PhaseRLError(f"one {command.positional.upper()} only, got {len(bare)}: {' '.join(bare)}; {command.usage}")
    return pairs, bare


def parse(command: Command, argv: Sequence[str]) -> Any:
    """The command's config dataclass from ``key=value`` arguments; a one-line PhaseRLError
    naming the key for an unknown key, a bad value or a missing required key."""
    pairs, bare = _split(command, argv)
    table = {k.name: k for k in keys(command.schema)}
    groups = _groups(command.schema)
    cfg = OmegaConf.structured(command.schema)
    for key, value in pairs:
        if key not in table and key not in groups:
            raise _unknown_key(command, key, list(table))
        try:
            cfg = _set(cfg, table, key, value)
        except OmegaConfBaseException as error:
            raise PhaseRLError(f"{key}={value}: {_first_line(str(error))}") from None
    if bare:
        name = command.positional
        if not OmegaConf.is_missing(cfg, name):
            raise PhaseRLError(f"{name.upper()} given twice ({bare[0]} and {name}={cfg[name]}); {command.usage}")
        cfg[name] = bare[0]
    for key in table.values():
        if key.required and OmegaConf.is_missing(cfg, key.name):
            what = key.name.upper() if key.name == command.positional else f"{key.name}=..."
            raise PhaseRLError(f"missing {what} ({key.help}); {command.usage}")
    try:
        return OmegaConf.to_object(cfg)
    except OmegaConfBaseException as error:
        raise PhaseRLError(_first_line(str(error))) from None


def main(
    command: Command, run: Callable[[list[str]], str], argv: Sequence[str] | None = None, *, summary: TextIO | None = None
) -> int:
    """A command's entry point: ``--help`` (exit 0), or ``run(argv)`` through
    :func:`~phase_rl.errors.run_command` (its summary, or one ``error:`` line and exit 2)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if wants_help(argv):
        return show(help_text(command))
    return run_command(run, argv, summary=summary)


class Stopped(Exception):
    """SIGTERM during a live command run by :func:`main_until_stopped`: stop as Ctrl-C does."""


def _raise_stopped(signum, frame):
    raise Stopped()


def main_until_stopped(command: Command, run: Callable[[list[str]], str], argv: Sequence[str] | None = None) -> int:
    """:func:`main` for a live command: its summary on stderr (stdout may carry data) and, in the
    main thread, SIGTERM raised as :class:`Stopped` (``run`` handles it as it handles Ctrl-C)."""
    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_stopped) if in_main else None
    try:
        return main(command, run, argv, summary=sys.stderr)
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)


def show(text: str) -> int:
    """Print ``text`` on stdout and return 0, quietly when stdout is closed early (``| head``)."""
    try:
        print(text)
        sys.stdout.flush()
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # keep the exit's flush quiet
    return 0


# --------------------------------------------------------------------------- checks before the work


def check_input(key: str, value: str | os.PathLike) -> Path:
    """The path of an input file that exists, is a file and can be read; else one line naming ``key``."""
    path = Path(value).expanduser()
    where = f"{key}={value}"
    if path.is_dir():
        raise PhaseRLError(f"{where}: is a directory, not a file")
    if not path.exists():
        raise PhaseRLError(f"{where}: no such file")
    if not path.is_file():
        raise PhaseRLError(f"{where}: not a regular file")
    if not os.access(path, os.R_OK):
        raise PhaseRLError(f"{where}: cannot be read (permission denied)")
    return path


def check_checkpoint(key: str, value: str | os.PathLike | None) -> None:
    """A checkpoint given by path exists and is a readable file (None: the shipped one); its
    content is checked when it is loaded."""
    if value is not None and not Path(value).expanduser().exists():
        raise PhaseRLError(f"{key}={value}: checkpoint not found")
    if value is not None:
        check_input(key, value)


def writable_folder(where: str, folder: Path) -> None:
    """Write a probe file into ``folder`` and remove it: the truth about permissions, read-only
    file systems and pseudo file systems (/proc) that ``os.access`` does not tell."""
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".phase_rl-probe-")
    except OSError as error:
        raise PhaseRLError(f"{where}: cannot write in {folder} ({error.strerror or error})") from None
    os.close(fd)
    os.unlink(probe)


def check_output(key: str, value: str | os.PathLike, *, inputs: Sequence[Path] = ()) -> str | None:
    """Refuse an output path that cannot be written, before any work (one line naming ``key``).

    Returns None, or a note for the summary when the output's folder does not exist yet
    (it is created when the output is written).
    """
    path = Path(value).expanduser()
    where = f"{key}={value}"
    if path.is_dir():
        raise PhaseRLError(f"{where}: is a directory; give a file name in it")
    if path.exists() and not path.is_file():
        raise PhaseRLError(f"{where}: exists and is not a regular file")
    for source in inputs:
        if path.exists() and path.resolve() == Path(source).resolve():
            raise PhaseRLError(f"{where}: is the input file; give another output name")
    folder, missing = path.parent, []
    while not folder.exists():
        missing.append(folder)
        folder = folder.parent
    if not folder.is_dir():
        raise PhaseRLError(f"{where}: {folder} is a file, not a folder")
    writable_folder(where, folder)
    return f"created folder {missing[0]}" if missing else None


def installed(module: str) -> bool:
    """Whether ``module`` can be imported, without importing it (a module set to None in
    ``sys.modules``, as a failed or blocked import leaves it, is not installed)."""
    if module in sys.modules:
        return sys.modules[module] is not None
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(modules: Sequence[str], what: str, extra: str) -> None:
    """A one-line error naming the extra to install if one of ``modules`` is missing."""
    missing = [m for m in modules if not installed(m)]
    if missing:
        raise PhaseRLError(f'{what} needs {", ".join(missing)}: pip install "phase_rl[{extra}]"')
