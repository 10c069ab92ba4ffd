"""The documentation against the code: docs/options.md is generated from the options dataclasses
(every learner option has a description; the committed page is the generated one)."""
from __future__ import annotations

from pathlib import Path

from vmc_torch import options_doc
from vmc_torch.learners import LEARNERS

ROOT = Path(__file__).resolve().parents[1]


def test_every_learner_and_tracking_option_has_a_description():
    assert options_doc.missing_descriptions() == []


def test_options_page_lists_every_field_and_is_not_stale():
    page = (ROOT / options_doc.PAGE).read_text()
    for name, cls in LEARNERS.items():
        for field in cls.Options.__dataclass_fields__:
            assert f"`model.{field}`" in page, (name, field)
    assert page == options_doc.render(), "docs/options.md is stale: run python scripts/make_options_doc.py"


def test_descriptions_come_from_the_comments():
    """A trailing comment, a comment block above, inheritance and the "..." continuation."""
    from dataclasses import dataclass

    @dataclass
    class Base:
        a: int = 1  # the a option
        # the b option,
        # on two lines
        b: float = 2.0

    @dataclass
    class Child(Base):
        b: float = 3.0
        c: str = "x"  # ... more about b

    d = options_doc.describe(Child)
    assert d == {"a": "the a option", "b": "the b option, on two lines", "c": "(with `b`) more about b"}
