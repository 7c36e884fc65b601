"""The recording schema is data (pipeline.schema): docs/recording.md's tables are generated from it, and the
names the code uses are the table's."""

from __future__ import annotations

from pathlib import Path

from pipeline import recording, schema

DOC = Path(__file__).resolve().parents[2] / "docs" / "recording.md"


def test_the_docs_tables_are_the_schema() -> None:
    text = DOC.read_text(encoding="utf-8")
    stale = "docs/recording.md is stale: run python -m pipeline.schema --write docs/recording.md"
    assert schema.render_doc(text) == text, stale


def test_every_named_path_is_declared_and_every_declared_path_is_named() -> None:
    not_paths = {"SCHEMA_NAME", "APPLICATION_ID", "TIMELINE_FRAME", "TIMELINE_TIME"}
    named = {v for k, v in vars(schema).items() if k.isupper() and isinstance(v, str) and k not in not_paths}
    assert schema.META in named and schema.ANALYSIS_VOLUME_LUMEN in named
    assert schema.undeclared(named) == []
    assert len({e.path for e in schema.ENTITIES}) == len(schema.ENTITIES)  # no path twice
    # The recording module re-exports the same names (what `from pipeline import recording as schema` reads).
    for k, v in vars(schema).items():
        if k.isupper() and isinstance(v, str) and v in schema.BY_PATH:
            assert getattr(recording, k) == v, k
    assert (recording.SCHEMA_VERSION, recording.SCHEMA_NAME) == (schema.SCHEMA_VERSION, schema.SCHEMA_NAME)


def test_undeclared_names_what_is_not_in_the_schema() -> None:
    assert schema.undeclared(["/us/bmode", "analysis/imt_mm", "__properties"]) == []
    assert schema.undeclared(["/us/bmode/other", "analysis/series/x"]) == ["analysis/series/x", "us/bmode/other"]
