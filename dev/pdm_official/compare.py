"""Print every official-vs-port comparison of the case files (run in our environment).

python dev/pdm_official/compare.py [CASE.json ...]
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from tests.eval.pdm.test_official_cases import CASES, CONTINUOUS, TOLERANCE, port_values  # noqa: E402


def main(argv: list[str]) -> None:
    paths = [Path(p) for p in argv] or CASES
    bad = 0
    for path in paths:
        case = json.loads(path.read_text())
        with tempfile.TemporaryDirectory() as tmp:
            ours = port_values(case, Path(tmp))
        for version, frames in sorted(case.get("official", {}).items()):
            for frame, official in frames.items():
                for plan, values in official["plans"].items():
                    cells = []
                    for key, value in values.items():
                        if key == "raw_progress":
                            continue
                        mine = ours[version][frame][plan][key]
                        tolerance = TOLERANCE if key in CONTINUOUS else 0.0
                        flag = "" if abs(mine - value) <= tolerance + 1e-9 else " <-"
                        bad += bool(flag)
                        short = "".join(w[0] for w in key.split("_")).upper()
                        cells.append(f"{short} {value:.3f}/{mine:.3f}{flag}")
                    print(f"{path.stem} {version} f{frame} {plan}: " + ", ".join(cells))
    print(f"{bad} disagreement(s) (official/port)")


if __name__ == "__main__":
    main(sys.argv[1:])
