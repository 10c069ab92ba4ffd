"""docs/options.md, generated from the options dataclasses, so the page cannot drift from the code.

An option's description is its comment in the dataclass: the comment at the end of its line, or
else the comment lines right above it (a class that only changes a default inherits its parent's
description). A comment starting with "..." continues the option above it. `render()` returns
the page; `scripts/make_options_doc.py` writes it; tests/test_docs.py checks that the committed
page equals `render()` and that every learner option has a description.
"""
from __future__ import annotations

import dataclasses
import inspect
import io
import textwrap
import tokenize
from typing import Dict, List, Optional, Tuple

PAGE = "docs/options.md"


def field_comments(cls) -> Dict[str, str]:
    """{field name: description} from the comments in `cls`'s own source (not its bases')."""
    source = textwrap.dedent(inspect.getsource(cls))
    lines = source.splitlines()
    comments: Dict[int, str] = {}  # line number (1-based) -> comment text
    code_lines = set()
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string.lstrip("#").strip()
        elif tok.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.ENDMARKER):
            for n in range(tok.start[0], tok.end[0] + 1):
                code_lines.add(n)
    names = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
    out: Dict[str, str] = {}
    body_indent: Optional[int] = None
    for n, line in enumerate(lines, 1):
        stripped = line.lstrip()
        indent = len(line) - len(stripped)
        name = stripped.split(":", 1)[0].strip()
        if n == 1 or not stripped or stripped.startswith("#") or ":" not in stripped or name not in names:
            continue
        if body_indent is None:
            body_indent = indent
        if indent != body_indent:
            continue
        text = comments.get(n)
        if text is None:  # the comment block right above
            above, k = [], n - 1
            while k >= 1 and k in comments and k not in code_lines:
                above.insert(0, comments[k])
                k -= 1
            text = " ".join(above) if above else None
        if text:
            out[name] = text
    return out


def describe(cls) -> Dict[str, str]:
    """{field: description} for every field of dataclass `cls`, looked up along its MRO; an option
    whose comment starts with "..." continues the option before it in the class."""
    found: Dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass) and klass.__module__ != "types":
            try:
                found.update(field_comments(klass))
            except (OSError, TypeError):  # made by make_dataclass: no source
                pass
    out: Dict[str, str] = {}
    topic = None  # the last option whose comment did not start with "..."
    for f in dataclasses.fields(cls):
        text = found.get(f.name, "")
        if text.startswith("...") and topic is not None:
            text = f"(with `{topic}`) {text[3:].strip()}"
        elif text:
            topic = f.name
        out[f.name] = text
    return out


def default_of(f: dataclasses.Field):
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None


def _value(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return v if v not in ("???",) else "(required)"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if dataclasses.is_dataclass(v):
        return "(group)"
    return repr(v)


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def table(cls, prefix: str, test_time_prefix: Optional[str] = None, skip=()) -> List[str]:
    """Markdown rows for `cls`'s fields: override, default, (test-time override), description."""
    desc = describe(cls)
    head = "| option | default | what it does |" if test_time_prefix is None else \
        "| option | default | on a trained network | what it does |"
    rows = [head, "| --- | --- | --- |" if test_time_prefix is None else "| --- | --- | --- | --- |"]
    for f in dataclasses.fields(cls):
        if f.name in skip or dataclasses.is_dataclass(default_of(f)) or f.name == "model":
            continue
        cells = [f"`{prefix}{f.name}`", f"`{_value(default_of(f))}`"]
        if test_time_prefix is not None:
            cells.append(f"`{test_time_prefix}{f.name}`" if f.metadata.get("test_time") else "")
        cells.append(_cell(desc[f.name]))
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def sections() -> List[Tuple[str, str, type, str, Optional[str], tuple]]:
    """(heading, note, dataclass, override prefix, test-time prefix, fields to skip) per table."""
    from . import config
    from .learners import LEARNERS
    from .tracking import TrackOptions

    out = []
    for name in ("sc", "sc_paper", "ksom", "ibvs"):
        cls = LEARNERS[name]
        opts = cls.Options
        doc = " ".join((inspect.getdoc(opts) or "").split("\n\n")[0].split())
        note = f"`{opts.__name__}` in `{opts.__module__.replace('.', '/')}.py`. {doc}"
        out.append((f"`model={name}`", note, opts, "model.", "reach.", ()))
    out.append(("`evaluate ... tracking.<option>` (trajectories)",
                "`TrackOptions` in `vmc_torch/tracking.py`; unset: the default below (`mode`: track for "
                "`model=sc`, reach for the others).", TrackOptions, "tracking.", None, ("neighbourhood", "sigma")))
    app_sections = [("`python -m vmc_torch.train`", "`TrainApp` in `vmc_torch/config.py`.", "TrainApp", ""),
                    ("`train`: `data.*`", "", "DataConf", "data."),
                    ("`train`: `eval.*`", "", "EvalConf", "eval."),
                    ("`train`: `log.*`", "", "LogConf", "log."),
                    ("`train`: `checkpoint.*`", "", "CheckpointConf", "checkpoint."),
                    ("`python -m vmc_torch.evaluate`", "`EvaluateApp` in `vmc_torch/config.py`; `reach.<option>`: "
                     "the test-time options above.", "EvaluateApp", ""),
                    ("`evaluate`: `task.*`", "", "TaskConf", "task."),
                    ("every entry point: `robot.*`", "", "RobotConf", "robot."),
                    ("every entry point: `plant.*`", "", "PlantConf", "plant."),
                    ("`python -m vmc_torch.plant`", "", "PlantApp", ""),
                    ("`python -m vmc_torch.calibrate`", "`CalibrateApp` in `vmc_torch/config.py`.", "CalibrateApp", "")]
    for heading, note, cls_name, prefix in app_sections:
        cls = getattr(config, cls_name, None)
        if cls is not None:
            out.append((heading, note, cls, prefix, None, ()))
    return out


def render() -> str:
    lines = ["# Options", "",
             "Every option of every learner and entry point, with its default. Generated from the options",
             "dataclasses by `python scripts/make_options_doc.py` (descriptions are the code's comments;",
             "do not edit by hand: `tests/test_docs.py` fails when this page is stale). Set one as a Hydra",
             "override: `python -m vmc_torch.train model=sc model.explore=0.02`. Options with an",
             "\"on a trained network\" entry may be changed on a checkpoint:",
             "`python -m vmc_torch.evaluate checkpoint=... reach.probe=0`.", ""]
    for heading, note, cls, prefix, tt, skip in sections():
        lines += [f"## {heading}", ""]
        if note:
            lines += [note, ""]
        lines += table(cls, prefix, tt, skip) + [""]
    return "\n".join(lines)


def missing_descriptions() -> List[str]:
    """`model.<option>` / `tracking.<option>` names that have no description (must be empty)."""
    out = []
    for heading, _, cls, prefix, _, skip in sections():
        if prefix in ("model.", "tracking."):
            out += [f"{prefix}{k} ({cls.__name__})" for k, v in describe(cls).items() if not v and k not in skip]
    return out


__all__ = ["PAGE", "render", "describe", "field_comments", "missing_descriptions"]
