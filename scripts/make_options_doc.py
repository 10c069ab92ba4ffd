"""Write docs/options.md from the options dataclasses (vmc_torch.options_doc.render).

    python scripts/make_options_doc.py          # rewrite the page
    python scripts/make_options_doc.py --check  # exit 1 if the committed page is stale
"""
import argparse
import sys
from pathlib import Path

from vmc_torch import options_doc

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only check that the page is up to date")
    args = ap.parse_args()
    page = ROOT / options_doc.PAGE
    text = options_doc.render()
    missing = options_doc.missing_descriptions()
    if missing:
        print(f"options without a description (a comment in the dataclass): {', '.join(missing)}", file=sys.stderr)
        return 1
    if args.check:
        if not page.exists() or page.read_text() != text:
            print(f"{options_doc.PAGE} is stale: run python scripts/make_options_doc.py", file=sys.stderr)
            return 1
        return 0
    tmp = page.with_name(page.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(page)
    print(f"wrote {page.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
