"""The command line shared by the run-folder reports (``stbp_report``, ``approach_report``)."""
from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path


def run_report(ap: argparse.ArgumentParser, args: argparse.Namespace, build: Callable[[], dict],
               markdown: Callable[[dict], str]) -> None:
    """``build()`` the report (a bad run folder is the parser's error, exit code 2), write it as
    JSON to ``args.json`` if given, and print its markdown."""
    try:
        rep = build()
    except (ValueError, FileNotFoundError) as e:
        ap.error(str(e))
    if args.json:
        Path(args.json).write_text(json.dumps(rep, indent=2))
    print(markdown(rep), end="")
