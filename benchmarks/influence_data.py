"""Build the labelled influence data of one environment: a DDPG+HER agent, then episodes with exact influence labels.

The stages, the dataset sizes and the layout on disk are described in ``common.py`` (section "Influence data"), whose
functions ``influence_detection.py`` calls as well. Processes that build different parts or splits can run side by
side, e.g. ``--stages data --parts random`` beside ``--stages agent``.

Run ``python benchmarks/influence_data.py --env OneDSlide-v0`` to build the data of one environment.
"""

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from common import INFLUENCE_ENV_IDS, build_all, data_summary, make_plan


def main(argv: list[str] | None = None) -> int:
    """Command line: ``--env``, ``--cache``, ``--stages``, ``--smoke``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="OneDSlide-v0", choices=INFLUENCE_ENV_IDS)
    parser.add_argument("--cache", default="results/cache/influence", type=Path)
    parser.add_argument("--stages", default="agent,data", help="comma-separated subset of agent,data")
    parser.add_argument("--parts", default="random,agent", help="comma-separated subset of random,agent (data stage)")
    parser.add_argument("--splits", default=None, help="comma-separated subset of train,val,test (data stage)")
    parser.add_argument("--smoke", action="store_true", help="tiny sizes (seconds)")
    args = parser.parse_args(argv)
    plan = make_plan(args.env, smoke=args.smoke)
    parts = tuple(args.parts.split(","))
    splits = tuple(args.splits.split(",")) if args.splits else None
    build_all(args.cache, plan, tuple(args.stages.split(",")), parts, splits)
    summary = data_summary(args.cache, plan) if "data" in args.stages and "agent" in parts else {}
    print(json.dumps({"plan": asdict(plan), "summary": summary}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
