"""The base of every config section."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """Unknown keys are errors (never silently ignored), values are frozen.

    Every field carries a description (a docstring under the field, or `description=`):
    it goes into schemas/config.schema.json, which editors show beside the key. A test
    fails on a field without one. The docstrings are read from the source only when the
    schema is generated (guidelube.config.schema), not at import: pydantic's
    `use_attribute_docstrings` parses every class's source (inspect, tokenize, ast) and was
    half the import time of the config on the box. So a docstring is not the field's
    `FieldInfo.description` at run time; the schema is where it is read.
    """

    # defer_build: a section's own validator is built only when a section is validated on
    # its own; Config's validator covers them all. Building every section's validator at
    # import cost the box 0.6 MB and a fifth of its start-up.
    model_config = ConfigDict(extra="forbid", frozen=True, defer_build=True)
