"""Print the simulator's layout tables (state, flags, phases, observation) as Markdown, or
refresh them in a document between the markers ``<!-- layout:begin -->`` and
``<!-- layout:end -->``:

    uv run python experiments/print_layout.py                          # print
    uv run python experiments/print_layout.py --write docs/simulator.md  # refresh the doc

The tables come from ``fe3lite.layout`` (declared once); tests/test_sim_docs.py fails when the
doc is out of date.
"""

import argparse
import pathlib
import sys

from fe3lite.layout import tables_markdown

BEGIN, END = "<!-- layout:begin -->", "<!-- layout:end -->"


def replace_block(text: str, block: str) -> str:
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise ValueError(f"the document must contain {BEGIN} ... {END} exactly once, in that order")
    head, rest = text.split(BEGIN)
    _, tail = rest.split(END)
    return f"{head}{BEGIN}\n{block}\n{END}{tail}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", metavar="PATH", help="refresh the tables inside PATH instead of printing them")
    args = ap.parse_args()
    if args.write is None:
        print(tables_markdown())
        return
    path = pathlib.Path(args.write)
    try:
        path.write_text(replace_block(path.read_text(), tables_markdown()))
    except (OSError, ValueError) as e:
        sys.exit(f"{path}: {e}")
    print(f"refreshed the layout tables in {path}")


if __name__ == "__main__":
    from fe3lite_cli.main import run_script

    sys.exit(run_script(main, "print_layout.py"))
