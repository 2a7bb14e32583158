"""``make demo``: until the daemon lands, print the model's numbers at the home pose."""

from __future__ import annotations

import sys
from pathlib import Path

from arrowd.model import load_model
from arrowd.report import model_summary


def main() -> int:
    cfg = Path(__file__).resolve().parent.parent / "config" / "arrow.yaml"
    print(model_summary(load_model(cfg)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
