"""Train a Double DQN separation-assurance agent: ``fe3lite train``.

    uv run python experiments/train.py --preset quick
    uv run python experiments/train.py --preset paper --name paper-s0 --set seed=0

Same arguments as ``fe3lite train --help`` (fe3lite_cli/train.py), which lists every config field.
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fe3lite_cli.train import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main(prog="experiments/train.py"))
