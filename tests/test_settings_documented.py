"""Every setting is a documented CURRENTS_ variable: a row of the README's table."""

from pathlib import Path

from service.settings import Settings

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def test_every_setting_has_a_row_in_the_readme():
    rows = {line.split("|")[1].strip().strip("`") for line in README.splitlines() if line.startswith("| `CURRENTS_")}
    wanted = {f"CURRENTS_{name.upper()}" for name in Settings.model_fields}
    assert wanted <= rows, f"undocumented: {sorted(wanted - rows)}"
