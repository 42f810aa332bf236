"""Every built-in MIL case gives the very bytes it gave before the restructuring (issue 11).

``tests/data/mil_digests.json`` holds the SHA-256 of each case's ``timeseries.csv`` and
``kpis.json`` (less its ``timing``: the wall time a run took), recorded on main before any
module moved. ``python tests/test_digests.py`` records them again: only ever after a change
that is meant to change the results, said so in its commit. Floating point is bit-exact only
for the same numpy/scipy build on the same kind of CPU, so the record names them; elsewhere
the test says why it cannot judge instead of failing on rounding.
"""

from __future__ import annotations

import hashlib
import json
import platform
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy

from rthm.cases import CASES
from rthm.cli import main

RECORD = Path(__file__).parent / "data" / "mil_digests.json"
FILES = ("timeseries.csv", "kpis.json")


def _environment() -> dict[str, str]:
    return {"numpy": np.__version__, "scipy": scipy.__version__,
            "machine": platform.machine(), "python": platform.python_version()}


def _content(path: Path) -> bytes:
    """The file's bytes; for kpis.json without ``timing`` (the wall time the run took)."""
    if path.name != "kpis.json":
        return path.read_bytes()
    kpis = json.loads(path.read_text())
    assert "wall_time" in kpis.pop("timing")  # what is left out, and only that
    return json.dumps(kpis, sort_keys=True).encode()


def _digests(case: str, out: Path) -> dict[str, str]:
    assert main(["run", case, "--out", str(out), "--no-report"]) == 0
    return {name: hashlib.sha256(_content(out / name)).hexdigest() for name in FILES}


def _record() -> dict[str, object]:
    return json.loads(RECORD.read_text())


@pytest.mark.parametrize("case", sorted(CASES))
def test_case_is_bit_identical_to_the_record(case: str, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    record = _record()
    if record["environment"] != _environment():
        pytest.skip(f"digests recorded with {record['environment']}, here {_environment()}: "
                    "bit-exact floating point cannot be compared across builds")
    got = _digests(case, tmp_path / case)
    capsys.readouterr()
    assert got == record["cases"][case]  # type: ignore[index]


def test_the_record_covers_every_built_in_case() -> None:
    assert sorted(_record()["cases"]) == sorted(CASES)  # type: ignore[arg-type]


if __name__ == "__main__":  # record the digests (see the module docstring)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        cases = {case: _digests(case, Path(tmp) / case) for case in sorted(CASES)}
    RECORD.parent.mkdir(exist_ok=True)
    RECORD.write_text(json.dumps({"environment": _environment(), "cases": cases}, indent=1)
                      + "\n")
    print(f"recorded {len(cases)} cases in {RECORD}", file=sys.stderr)
