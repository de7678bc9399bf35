"""Rewrite the contract tables in docs/ros.md from ``interface.contract.markdown_tables()``.

    .venv/bin/python scripts/update_ros_tables.py          # rewrite docs/ros.md
    .venv/bin/python scripts/update_ros_tables.py --check  # exit 1 if it is stale

``tests/test_contract.py`` fails while the page and the contract differ.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from preterm_lung_sim.interface.contract import markdown_tables

PAGE = Path(__file__).resolve().parent.parent / "docs" / "ros.md"
BEGIN = "<!-- contract tables: begin"
END = "<!-- contract tables: end -->"


def split(text: str) -> tuple[str, str, str]:
    """(before and the begin marker line, the tables, the end marker and after)."""
    start = text.index(BEGIN)
    start = text.index("\n", start) + 1
    end = text.index(END, start)
    return text[:start], text[start:end], text[end:]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check; exit 1 when stale")
    ap.add_argument("--page", type=Path, default=PAGE, help="the page (default docs/ros.md)")
    args = ap.parse_args()
    page: Path = args.page
    head, tables, tail = split(page.read_text())
    fresh = markdown_tables().rstrip("\n") + "\n"
    if tables == fresh:
        return 0
    if args.check:
        print(f"{page}: contract tables are stale; run {sys.argv[0]}", file=sys.stderr)
        return 1
    page.write_text(head + fresh + tail)
    print(f"rewrote the contract tables in {page}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
