"""The README's results table is the one docs/results gives (tools/readme_results.py).

It went stale once (issue 28: 5.00 against docs/results' 4.75, 3.25 against 2.75), so the
table is generated, and this test compares the README with what docs/results renders.
"""

from __future__ import annotations

import json
import shutil

from tools import readme_results as rr


def test_the_readmes_table_is_the_one_docs_results_gives():
    readme = rr.README.read_text(encoding="utf-8")
    assert rr.current(readme) == rr.render(), "run: python tools/readme_results.py"


def test_every_row_names_its_scenario_and_comes_from_its_file(tmp_path):
    results = tmp_path / "results"
    for _, scenario in rr.ROWS:
        shutil.copytree(rr.RESULTS / f"montecarlo-{scenario}", results / f"montecarlo-{scenario}")
    path = results / "montecarlo-melt-cushion-soft" / "montecarlo.json"
    data = json.loads(path.read_text())
    data["table"][0]["max_v_violation_mm_s"] = 3.25  # the stale figure of the README
    path.write_text(json.dumps(data))
    rows = {ln.split(" | ")[0]: ln for ln in rr.render(results).splitlines() if ln.startswith("|")}
    row = rows["| melt cushion 2 D_s, nominal (paper)"]
    assert "`melt-cushion-soft`" in row and "| 3.25 (6.5) |" in row
    assert "`melt-cushion-stiff`" in rows["| melt cushion D_s/2, nominal (paper)"]


def test_check_fails_on_a_stale_readme_and_the_tool_rewrites_it(tmp_path, monkeypatch):
    readme = tmp_path / "README.md"
    text = rr.README.read_text(encoding="utf-8")
    readme.write_text(text.replace("| 4.75 (8.4) |", "| 5.00 (8.4) |"), encoding="utf-8")
    monkeypatch.setattr(rr, "README", readme)
    assert rr.main(["--check"]) == 1
    assert rr.main([]) == 0
    assert readme.read_text(encoding="utf-8") == text
    assert rr.main(["--check"]) == 0
