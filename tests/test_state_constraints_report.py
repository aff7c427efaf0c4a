"""Smoke test of reports/state_constraints.py (issue 8's comparison of the two routes).

Runs the script with ``--quick`` (double_integrator_velocity, a few hundred
states) into a temporary directory and checks that the report is written
with its tables and figures and that the script's own soundness checks
passed: no reported bound below the actual error in either route, every
state within the tolerance with ``--fallback exact``, no measured violation
above the certified violation bound.
"""

from __future__ import annotations

import importlib.util
import json
import re

from conftest import ROOT

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _script():
    spec = importlib.util.spec_from_file_location("state_constraints_report",
                                                  ROOT / "reports" / "state_constraints.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_quick_report_is_written_and_sound(tmp_path):
    code = _script().main(["--quick", "--out", str(tmp_path)])
    md = (tmp_path / "state_constraints.md").read_text()
    doc = json.loads((tmp_path / "state_constraints.json").read_text())

    assert code == 0
    assert "## Route 1: the hard MPC, certified state by state" in md
    assert "| problem | units / variables | build states (vertices + random) |" in md
    assert "## Route 2: the soft MPC, certified a priori" in md
    assert "## The two routes side by side" in md
    assert "| double_integrator_velocity | 20 / 10 | 0 + 100 |" in md  # the hard route solves no vertex
    assert "## Time per state, against DAQP's C solve" in md
    # the depth is labelled as what it is, in the side-by-side table
    assert re.search(r"\| double_integrator_velocity \| the hard MPC \| \d+ \(measured cap, not a bound\) \|", md)
    assert re.search(r"\| the soft MPC \(W = 1000\) \| \d+ \(certified, box\) \|", md)
    assert "**All passed**" in md and "**FAIL**" not in md

    assert doc["checks_passed"] is True
    assert doc["checks"] and all(c["passed"] for c in doc["checks"])
    (r,) = doc["results"]
    assert r["name"] == "double_integrator_velocity" and r["infeasible"] == 0
    # DAQP, the timing reference, solved the same states to the exact MPC, every one optimal
    d = r["daqp_hard"]
    assert d["not_optimal"] == 0 and d["error_max"] < 1e-8 and 0 < d["us_median"] <= d["us_p99"]
    r1 = r["route1"]
    assert r1["build_exit"] == 0 and r1["claim"] == "measured"
    assert r1["states"] == 300 and r1["unsound"] == 0
    assert r1["fallback_status"] == "ok" and r1["fallback_above_tol"] == 0
    assert r1["curve_certified"][-1] == r1["certified_share"]
    assert r1["us_per_state"] > 0 and r1["error_max_fallback"] <= 1e-9
    # issue 8's checklist: the problems of this quick run are checked, the others are "not checked"
    met = {t["target"].split(":")[0]: t["met"] for t in doc["targets"]}
    assert met["afti16_pitch"] is None and met["quadcopter"] is None
    assert all(t["met"] is True for t in doc["targets"] if t["target"].startswith("double_integrator_velocity"))
    assert len(r["route2"]) == 2
    for s in r["route2"]:
        assert s["build_exit"] == 0 and s["certified"] and s["units"] == s["variables"] == 20
        assert s["unsound"] == 0 and s["uncertified"] == 0
        # the sharper bound is never above build's, and neither is below a measured violation
        assert s["violation_max"] <= s["violation_bound_vertexwise"] <= s["violation_bound"]
        assert s["daqp_soft"]["not_optimal"] == 0 and s["daqp_soft"]["error_max"] < 1e-8
    # a larger weight: smaller violation bound, deeper certified network
    w10, w1e3 = r["route2"]
    assert w1e3["violation_bound"] < w10["violation_bound"] and w1e3["depth"] > w10["depth"]

    for name in ("state_constraints_route1_certified.png", "state_constraints_route2_weight.png"):
        path = tmp_path / "figures" / name
        assert path.read_bytes()[:8] == PNG_MAGIC
        assert f"figures/{name}" in md

    # --combine rewrites the same report from the JSON alone
    mod, out = _script(), tmp_path / "combined"
    assert mod.main(["--combine", str(tmp_path), "--out", str(out)]) == 0
    md2 = (out / "state_constraints.md").read_text()
    assert md2.split("\n", 3)[3] == md.split("\n", 3)[3]  # all but the title and the command line
