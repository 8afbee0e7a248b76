"""Meta-tests: what users read is generated from, or checked against, the code."""

from __future__ import annotations

import json
import re

from tests.conftest import ROOT


def test_configuration_reference_is_current():
    from aerorom_service.offline.config import reference_markdown

    assert (ROOT / "docs" / "configuration.md").read_text() == reference_markdown(), (
        "docs/configuration.md is stale: python -m aerorom_service.offline.config > docs/configuration.md"
    )


def test_every_schema_is_valid_json_schema():
    jsonschema = __import__("jsonschema")
    for path in sorted((ROOT / "schemas").glob("*.schema.json")):
        schema = json.loads(path.read_text())
        jsonschema.Draft202012Validator.check_schema(schema)


def test_readme_starts_with_the_two_commands():
    text = (ROOT / "README.md").read_text()
    first = text.index("make demo")
    assert first < 1500 and "make test" in text[first : first + 300]


def test_docs_links_resolve():
    for md in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]:
        for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", md.read_text()):
            if "://" in target:
                continue
            assert (md.parent / target).exists(), f"{md.relative_to(ROOT)} links to missing {target}"
