"""The reference pages keep up with the code: every scenario key has its row in docs/scenario.md."""

import re
from pathlib import Path

from siloflow.scenario.schema import schema_keys

DOCS = Path(__file__).resolve().parents[1] / "docs"


def test_every_scenario_key_has_a_row_in_the_scenario_reference():
    text = (DOCS / "scenario.md").read_text()
    rows = set(re.findall(r"^\| `([a-z_]+)` \|", text, flags=re.M))
    missing = [key for key in schema_keys() if key.rsplit(".", 1)[-1] not in rows]
    assert not missing, f"docs/scenario.md has no table row for {missing}"
