"""The docs, configs, code and shipped checkpoints speak of versions, commits and dates, not of
the project's history counted by ordinals (the patterns below, and the strings that test them,
are what is refused); the decision records stay one screen each. docs/results.md is checked by
a test of its own."""

from __future__ import annotations

import pickletools
import re
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results.md"
DECISIONS = ROOT / "docs" / "decisions"
CHECKPOINTS = ROOT / "phase_rl" / "checkpoints"
MAX_RECORD_LINES = 45

_ORDINAL = (r"first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|"
            r"thirteenth|fourteenth|fifteenth|sixteenth|seventeenth|eighteenth|nineteenth|twentieth")
#: From "third" on, an ordinal without a noun after it is a history marker; "first" and "second"
#: are ordinary words (the first sample, the second turning point), checked with session/issue only.
_HIGH = _ORDINAL.split("|", 2)[2]
#: Nouns an ordinal from "third" on is ordinarily followed by (the third column, the tenth of a second).
_ORDINARY_NOUN = r"of|rounds?|columns?|rows?|epochs?|trials?|cycles?|turning|samples?|harmonic|amplitudes?|strokes?"
ORDINAL_HISTORY = re.compile(
    "|".join([
        rf"\b({_ORDINAL})\b[\w\s'’,-]{{0,20}}\bsessions?\b",  # the fifth session's, (sixth session,
        rf"\b({_ORDINAL})(['’]s)?\s+issues?\b",  # the fourth issue's
        r"\b(this|that|previous|next|later|earlier|last)\s+sessions?\b",  # this session, a later session
        rf"\b(since|until)\s+the\s+({_HIGH})\b",  # since the thirteenth
        rf"\bthe\s+({_HIGH})\s*[,;:)]|\(({_HIGH})\s*[,:)]",  # in the seventeenth), (twelfth, not shipped)
        rf"\b(in|from|by|after|before)\s+the\s+({_HIGH})\b(?!\s+({_ORDINARY_NOUN})\b)",  # in the sixth the
        rf"\b({_HIGH})['’]s\b",  # the seventh's network
        rf"\b({_HIGH})\s+and\s+(the\s+)?({_HIGH})\b",  # the sixth and seventh
        rf"\b({_HIGH})\s+(rounds?|runs?)\b",  # a sixth run
    ]),
    re.IGNORECASE,
)


def ordinal_history(text: str) -> list[str]:
    """Each phrase of ordinal history in ``text`` (matched across line breaks), as ``"line: phrase"``."""
    return [f"{text.count(chr(10), 0, match.start()) + 1}: {' '.join(match.group(0).split())!r}"
            for match in ORDINAL_HISTORY.finditer(text)]


def _checked_files() -> list[Path]:
    files = [p for p in (ROOT / "docs").rglob("*") if p.is_file() and p.suffix in {".md", ".yaml", ".py"}]
    files += [p for suffix in ("*.py", "*.yaml") for p in (ROOT / "phase_rl").rglob(suffix)]
    files += [ROOT / "README.md", ROOT / "CHANGELOG.md"]
    return sorted(p for p in files if p != RESULTS)


def _pickled_strings(checkpoint: Path) -> list[str]:
    """Every string pickled in a torch checkpoint, read without unpickling (or importing torch)."""
    with zipfile.ZipFile(checkpoint) as archive:
        data = archive.read(next(n for n in archive.namelist() if n.endswith("/data.pkl")))
    return [arg for _, arg, _ in pickletools.genops(data) if isinstance(arg, str)]


def test_the_pattern_tells_history_from_ordinary_ordinals():
    history = ["the fifth session's envelope", "(sixth session, `x`)", "since the thirteenth session",
               "group 2's since the seventeenth;", "in the seventeenth)", "(twelfth, not shipped)",
               "the seventh's network", "the sixth and seventh", "a later session", "this session's run",
               "the fourth issue's", "the sixth run at 18:21", "(sixteenth\nsession;", "in the sixth the envelope went",
               "that session's centre", "(fifth: 420 µs)"]
    ordinary = ["the first whole cycle", "the second turning point", "a third of an amplitude",
                "falls by a fifth", "a tenth of a second", "round 4 of 4", "issue 27", "a session's participants",
                "the first run of an install", "the third column", "the rows below the third are",
                "in the tenth of a second"]
    assert [t for t in history if not ordinal_history(t)] == []
    assert [t for t in ordinary if ordinal_history(t)] == []


def test_no_ordinal_history_in_docs_configs_code():
    found = {str(p.relative_to(ROOT)): hits for p in _checked_files() if (hits := ordinal_history(p.read_text()))}
    assert found == {}, "say what is true now, or a version / commit / date"


def test_no_ordinal_history_in_results_page():
    hits = ordinal_history(RESULTS.read_text())
    assert hits == [], f"docs/results.md: {len(hits)} ordinal history phrases, first {hits[:5]}"


def test_decision_records_are_one_screen_with_a_status():
    records = sorted(DECISIONS.glob("[0-9][0-9][0-9]-*.md"))
    assert records, "docs/decisions/NNN-*.md"
    too_long = {p.name: n for p in records if (n := len(p.read_text().splitlines())) > MAX_RECORD_LINES}
    no_status = [p.name for p in records if not re.search(r"^Status: \S", p.read_text(), re.MULTILINE)]
    assert too_long == {} and no_status == []
    numbers = [int(p.name[:3]) for p in records]
    assert numbers == list(range(1, len(records) + 1)), "numbered 001, 002, ... without gaps"
    index = (DECISIONS / "README.md").read_text()
    assert [p.name for p in records if f"({p.name})" not in index] == [], "the index links every record"


def test_no_ordinal_history_in_checkpoint_metadata():
    checkpoints = sorted(CHECKPOINTS.rglob("*.pt"))
    assert CHECKPOINTS / "estimator.pt" in checkpoints
    found = {str(p.relative_to(ROOT)): hits for p in checkpoints
             if (hits := [h for s in _pickled_strings(p) for h in ordinal_history(s)])}
    assert found == {}
    assert any("docs/decisions/" in s for s in _pickled_strings(CHECKPOINTS / "estimator.pt"))
