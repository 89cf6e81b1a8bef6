"""docs/controllers.md is the rendering of docs/controllers.json (never edited by hand)."""
import json
from pathlib import Path

from eclips_bringup.controller_comparison import CONTROLLERS, render

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_controllers_doc_is_the_rendering_of_its_json():
    doc = json.loads((DOCS / "controllers.json").read_text())
    assert (DOCS / "controllers.md").read_text() == render(doc), (
        "docs/controllers.md differs from its JSON: run "
        "`./eclips exec python -m eclips_bringup.controller_comparison --render-only`")
    for case in doc["cases"]:
        for row in case["rows"]:
            assert set(CONTROLLERS) <= set(row), f"a row misses controllers: {sorted(set(CONTROLLERS) - set(row))}"
