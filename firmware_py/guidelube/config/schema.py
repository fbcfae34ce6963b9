"""The JSON Schema of the config file, generated from the pydantic models.

schemas/config.schema.json is this module's output, checked in for editors and other tools
that validate a config without guidelube; a test fails when the two differ. Regenerate with
`python -m guidelube.config.schema > schemas/config.schema.json`. The cross-checks that
span sections (a signal naming a device that exists, max_on_s against the longest PRI) are
the models' own and are not expressible here: `guidelube config check` is the authority.

A field's description is the docstring under it (or its `description=`). The docstrings are
read here, from the config modules' source, when the schema is generated: the models do not
extract them at import (`use_attribute_docstrings` cost the controller half the import time
of its config), so this module does what pydantic's option did, for the schema only.
"""

from __future__ import annotations

import ast
import inspect
import json
import sys
from functools import cache
from typing import Any

from pydantic.json_schema import GenerateJsonSchema, JsonSchemaValue
from pydantic_core import core_schema

from guidelube.config import Config
from guidelube.config.base import Section

SCHEMA_ID = "https://guidelube.example/schemas/config.schema.json"


@cache
def _module_tree(module_name: str) -> ast.Module | None:
    try:
        source = inspect.getsource(sys.modules[module_name])
    except (OSError, TypeError, KeyError):  # no source installed: no docstrings
        return None
    return ast.parse(source)


def attribute_docstrings(cls: type[Any]) -> dict[str, str]:
    """{field name: docstring} of the string literals right under a field's annotation in
    the class body (as pydantic's use_attribute_docstrings reads them: cleandoc'ed)."""
    tree = _module_tree(cls.__module__)
    node = next((n for n in tree.body if isinstance(n, ast.ClassDef)
                 and n.name == cls.__qualname__), None) if tree is not None else None
    docs: dict[str, str] = {}
    if node is None:
        return docs
    for stmt, after in zip(node.body, node.body[1:], strict=False):
        if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
                and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)):
            docs[stmt.target.id] = inspect.cleandoc(after.value.value)
    return docs


class _WithFieldDocstrings(GenerateJsonSchema):
    """pydantic's JSON Schema, with each config field's docstring as its description
    (where it has no `description=` of its own)."""

    def model_schema(self, schema: core_schema.ModelSchema) -> JsonSchemaValue:
        json_schema = super().model_schema(schema)
        cls = schema["cls"]
        if isinstance(cls, type) and issubclass(cls, Section):
            docs = attribute_docstrings(cls)
            props = json_schema.get("properties", {})
            for name, field in cls.model_fields.items():
                key = field.alias or name
                if field.description is None and name in docs and key in props:
                    props[key] = {**props[key], "description": docs[name]}
        return json_schema


def config_json_schema() -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": SCHEMA_ID,
        "title": "guidelube config (TOML)",
        **Config.model_json_schema(mode="validation", schema_generator=_WithFieldDocstrings),
    }


def schema_text() -> str:
    return json.dumps(config_json_schema(), indent=2, sort_keys=True) + "\n"


if __name__ == "__main__":  # pragma: no cover - a maintenance entry point
    import sys

    sys.stdout.write(schema_text())
