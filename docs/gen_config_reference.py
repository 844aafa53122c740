"""Write docs/configuration.md from the Pydantic models, so the reference cannot drift.

python docs/gen_config_reference.py          # rewrites docs/configuration.md
python docs/gen_config_reference.py --check  # exits 1 if the file is out of date (tests)
"""

from __future__ import annotations

import argparse
import inspect
import re
import sys
import typing
from pathlib import Path

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from curriculum.config import RunConfig
from tasks.config import TaskConfig

OUT = Path(__file__).with_name("configuration.md")
TITLES = {"": "Run (top level of a YAML file)", "agent": "`agent`: TD3"}
"""Section titles other than the key path's."""


def _model_in(annotation) -> type[BaseModel] | None:
    """The Pydantic model a field holds, alone, optional or in a list; None for a plain value."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in typing.get_args(annotation):
        model = _model_in(arg)
        if model is not None:
            return model
    return None


def sections() -> list[tuple[str, type[BaseModel]]]:
    """(title, model) for the run and every block nested in it, each after its parent (the
    key path as YAML writes it: ``stages[].entry.warm_start``), then the stages' task."""
    found = [(TITLES[""], RunConfig)]

    def walk(model: type[BaseModel], path: str) -> None:
        for name, field in model.model_fields.items():
            sub = _model_in(field.annotation)
            if sub is None:
                continue
            key = f"{path}.{name}" if path else name
            if typing.get_origin(field.annotation) is list:
                key += "[]"
            found.append((TITLES.get(key, f"`{key}`"), sub))
            walk(sub, key)

    walk(RunConfig, "")
    return [*found, ("`stages[].task`: arguments of PathFollowing-v0", TaskConfig)]


def type_name(annotation) -> str:
    text = repr(annotation) if not isinstance(annotation, type) else annotation.__name__
    text = text.replace("typing.", "").replace("NoneType", "None")
    for prefix in ("agents.config.", "curriculum.config.", "tasks.config.", "annotated_types."):
        text = text.replace(prefix, "")
    text = re.sub(r"Annotated\[(\w+), Gt\(gt=0\)\]", r"positive \1", text)
    if typing.get_origin(annotation) is typing.Literal:
        text = " \\| ".join(repr(a) for a in typing.get_args(annotation))
    return text.replace("|", "\\|") if "\\|" not in text else text


def default_text(field) -> str:
    if field.default is PydanticUndefined and field.default_factory is None:
        return "**required**"
    value = field.default_factory() if field.default_factory is not None else field.default
    if isinstance(value, BaseModel):
        return "(defaults below)"
    return f"`{value!r}`"


def render() -> str:
    lines = [
        "# Configuration reference",
        "",
        "Generated from the Pydantic models by `python docs/gen_config_reference.py`; do not",
        "edit by hand. A YAML run config is a `RunConfig`; unknown keys are refused, and every",
        "error names the file, the key path and what is allowed. `curriculum validate CONFIG`",
        "checks a file and prints its plan.",
        "",
    ]
    for title, model in sections():
        lines += [f"## {title}", "", inspect.cleandoc(model.__doc__ or "").split("\n\n")[0], ""]
        lines += ["| key | type | default | meaning |", "| --- | --- | --- | --- |"]
        for name, field in model.model_fields.items():
            description = " ".join((field.description or "").split()).replace("|", "\\|")
            lines.append(
                f"| `{name}` | {type_name(field.annotation)} | {default_text(field)} "
                f"| {description} |"
            )
        lines.append("")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true")
    args = parser.parse_args()
    text = render()
    if args.check:
        if not OUT.is_file() or OUT.read_text() != text:
            print(f"{OUT} is out of date: run python docs/gen_config_reference.py")
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
