"""The benchmarks' reports: docs/<name>.md rendered from docs/<name>_results.json by templates/<name>.md.

The benchmarks measure and write their results; a report only formats them, so that a page can be rendered
again from its results alone:

    python -m benchmarks.report depth sfsm      # docs/depth.md and docs/sfsm.md again
"""

import argparse
import json
from pathlib import Path

import jinja2
import numpy as np

from .common import DOCS

TEMPLATES = Path(__file__).resolve().parent / "templates"


def _pct(value: float | None, digits: int = 1) -> str:
    """A share as a percentage; "–" for a value that was not measured."""
    return "–" if value is None else f"{100 * value:.{digits}f}"


def _fixed(value: float | None, digits: int = 2) -> str:
    """A number with ``digits`` decimals; "–" where not measured (None, or not finite)."""
    return "–" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def _signed(value: float | None, digits: int = 2) -> str:
    """A number with its sign and ``digits`` decimals; "–" where not measured (None, or not finite)."""
    return "–" if value is None or not np.isfinite(value) else f"{value:+.{digits}f}"


_ENVIRONMENT = jinja2.Environment(
    loader=jinja2.FileSystemLoader(TEMPLATES), undefined=jinja2.StrictUndefined, keep_trailing_newline=True,
    trim_blocks=True, lstrip_blocks=True, autoescape=False)
_ENVIRONMENT.filters.update(pct=_pct, fixed=_fixed, signed=_signed, median=lambda values: float(np.median(list(values))))


def results_path(name: str, docs: Path = DOCS) -> Path:
    return docs / f"{name}_results.json"


def render(name: str, docs: Path = DOCS) -> Path:
    """Write ``docs/<name>.md`` from ``docs/<name>_results.json``; returns the page's path."""
    results = json.loads(results_path(name, docs).read_text())
    page = docs / f"{name}.md"
    text = _ENVIRONMENT.get_template(f"{name}.md").render(**results)
    page.write_text(text.rstrip("\n") + "\n")  # one newline at the end, whichever sections the page has
    return page


def write(name: str, results: dict, docs: Path = DOCS) -> Path:
    """Write a benchmark's results (JSON) and render its page from them; returns the page's path."""
    docs.mkdir(parents=True, exist_ok=True)
    results_path(name, docs).write_text(json.dumps(results, indent=2) + "\n")
    page = render(name, docs)
    print(f"wrote {page} and {results_path(name, docs)}", flush=True)
    return page


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="+", help="reports to render, e.g. depth (see benchmarks/templates)")
    parser.add_argument("--docs", type=Path, default=DOCS)
    args = parser.parse_args()
    for name in args.names:
        print(render(name, args.docs))


if __name__ == "__main__":
    main()
