"""Every setting is a documented CURRENTS_ variable: a row of docs/operations.md's table."""

from pathlib import Path

from service.settings import Settings

TABLE = (Path(__file__).resolve().parents[1] / "docs" / "operations.md").read_text()


def test_every_setting_has_a_row_in_the_operations_table():
    rows = {line.split("|")[1].strip().strip("`") for line in TABLE.splitlines() if line.startswith("| `CURRENTS_")}
    wanted = {f"CURRENTS_{name.upper()}" for name in Settings.model_fields}
    assert wanted <= rows, f"undocumented: {sorted(wanted - rows)}"
