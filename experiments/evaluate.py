"""Evaluate a trained checkpoint greedily on a scenario set, with fly-out: ``fe3lite evaluate``.

    uv run python experiments/evaluate.py runs/quick-seed0/checkpoints/last.pt --count 1000 --side both

Same arguments as ``fe3lite evaluate --help`` (fe3lite_cli/evaluate.py).
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fe3lite_cli.evaluate import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(prog="experiments/evaluate.py"))
