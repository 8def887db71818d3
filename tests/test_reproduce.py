"""scripts/reproduce.py: the thesis' reference numbers, the comparison tables, and the --quick pipeline end to end."""

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from motionparallax.apps.reproduce import (
    PARTS,
    RIG_DEPTHS,
    all_finite,
    compare_depth_table,
    estimate_minutes,
    fmt_pm,
    format_depth_table,
    mean_std,
)
from motionparallax.reference import load_thesis_reference

ROOT = Path(__file__).resolve().parent.parent


def test_reference_file_has_the_thesis_tables_and_figures():
    ref = load_thesis_reference()
    t = ref["tables"]
    depths = {k: [r["depth"] for r in v["rows"]] for k, v in t.items()}
    assert depths["table_3_1"] == pytest.approx([1.0 + 0.1 * i for i in range(11)])
    assert depths["table_3_2"] == pytest.approx([1.25, 1.53, 1.77, 1.92])
    assert depths["table_3_3"] == [40, 50, 60, 70, 80, 90, 100]
    assert depths["table_3_4"] == [45, 65, 85]
    for name, table in t.items():
        scale = 100.0 if table["unit"] == "m" else 1.0
        for r in table["rows"]:  # the thesis' error column is |output − input| in cm
            assert r["error_cm"] == pytest.approx(abs(r["output"] - r["depth"]) * scale, abs=1e-6), (name, r)
        assert table["mae_cm"] == pytest.approx(
            sum(r["error_cm"] for r in table["rows"]) / len(table["rows"]), abs=0.01
        )
    f = ref["figures"]
    assert f["fig_2_11"]["value_px"] == 2.0 and f["fig_2_14"]["value_px"] == 1.0 and f["fig_3_8"]["range_px"] == [1, 2]
    assert all("quote" in v and "how" in v for v in f.values())
    # the evaluation's random depths and the rig capture are the thesis' depths
    ev = yaml.safe_load((ROOT / "motionparallax" / "conf" / "evaluate.yaml").read_text())
    assert ev["parallax"]["random_depths"] == pytest.approx(depths["table_3_2"])
    assert {round(d * 100) for d in RIG_DEPTHS} >= set(depths["table_3_3"]) | set(depths["table_3_4"])
    # shipped with the package
    assert "thesis.yaml" in (ROOT / "pyproject.toml").read_text()


def test_comparison_table_diff_and_mae_on_fixed_numbers():
    ref = {
        "unit": "m",
        "rows": [{"depth": 1.0, "output": 1.02, "error_cm": 2}, {"depth": 1.1, "output": 1.1, "error_cm": 0}],
    }
    seeds = [
        [{"depth_m": 1.0, "estimate_m": 1.01, "mae_m": 0.01}, {"depth_m": 1.1, "estimate_m": 1.13, "mae_m": 0.03}],
        [
            {"depth_m": 1.1, "estimate_m": 1.09, "mae_m": 0.01},
            {"depth_m": 1.0, "estimate_m": 1.03, "mae_m": 0.03},
            {"depth_m": 1.5, "estimate_m": 1.5, "mae_m": 0.0},
        ],
    ]  # any order; extra depths are ignored
    c = compare_depth_table(ref, seeds)
    r0, r1 = c["rows"]
    s = math.sqrt(2) * 0.01  # sample std of {1.01, 1.03}
    assert r0["ours_output"] == pytest.approx((1.02, s))
    assert r0["ours_error_cm"] == pytest.approx((2.0, 100 * s))
    assert r0["diff_cm"] == pytest.approx((0.0, 100 * s), abs=1e-9)
    assert r1["ours_error_cm"] == pytest.approx((2.0, 100 * s)) and r1["diff_cm"] == pytest.approx((2.0, 100 * s))
    assert c["mae"]["thesis_cm"] == pytest.approx(1.0)
    assert c["mae"]["ours_cm"] == pytest.approx((2.0, 0.0), abs=1e-9)
    assert c["mae"]["diff_cm"] == pytest.approx((1.0, 0.0), abs=1e-9)
    md = format_depth_table(c).splitlines()
    assert md[0] == (
        "| depth (m) | thesis output (m) | thesis error (cm) | ours output (m) | ours error (cm) | difference (cm) |"
    )
    assert md[2] == "| 1.00 | 1.02 | 2.00 | 1.020 ± 0.014 | 2.00 ± 1.41 | 0.00 ± 1.41 |"
    assert md[3] == "| 1.10 | 1.10 | 0.00 | 1.110 ± 0.028 | 2.00 ± 1.41 | 2.00 ± 1.41 |"
    assert md[4] == "| **MAE** |  | **1.00** |  | **2.00 ± 0.00** | **1.00 ± 0.00** |"
    # centimetre tables (the rig's 3.3/3.4)
    cm = compare_depth_table(
        {"unit": "cm", "rows": [{"depth": 45, "output": 47.9, "error_cm": 2.9}]},
        [[{"depth_m": 0.45, "estimate_m": 0.46, "mae_m": 0.01}]],
    )
    assert format_depth_table(cm).splitlines()[2] == "| 45 | 47.90 | 2.90 | 46.00 ± 0.00 | 1.00 ± 0.00 | -1.90 ± 0.00 |"
    with pytest.raises(KeyError):  # a thesis depth the evaluation did not cover
        compare_depth_table(ref, [[{"depth_m": 1.0, "estimate_m": 1.0, "mae_m": 0.0}]])
    assert mean_std([3.0]) == (3.0, 0.0) and fmt_pm((1.234, 0.5)) == "1.23 ± 0.50" and fmt_pm(None) == "—"
    assert not all_finite({"a": [1.0, (2.0, float("nan"))]}) and all_finite({"a": [1, (2.0, 0.0)], "b": None})
    assert estimate_minutes(PARTS, [0, 1, 2], 2, quick=False)["makespan_min"] < 120  # the default full run's budget


@pytest.mark.slow
def test_quick_reproduce_writes_every_section_with_finite_numbers(tmp_path, subprocess_env):
    out = tmp_path / "report"
    res = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "reproduce.py"), "--quick", "--seeds", "0", "--out", str(out)],
        env=subprocess_env,
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["problems"] == [] and set(rep["parts"]) == set(PARTS)
    for name, part in rep["parts"].items():
        assert part["seeds"] and not part["failed"], name
        assert all_finite(part), name
        assert part["timing"]["train_s"][0] > 0 and part["timing"]["span_s"] > 0
    ref = load_thesis_reference()["tables"]
    for part, names in (
        ("parallax_thesis", ("table_3_1", "table_3_2")),
        ("parallax", ("table_3_1", "table_3_2")),
        ("rig", ("table_3_3", "table_3_4")),
    ):
        for n in names:
            tab = rep["parts"][part]["tables"][n]
            assert [r["depth"] for r in tab["rows"]] == [r["depth"] for r in ref[n]["rows"]]
    for rel in rep["figures"].values():
        assert (out / rel).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    for heading in (
        "## Headline",
        "## Wall time per part",
        "### Fig. 2.11",
        "### Figs. 2.13/2.14",
        "## Fig. 3.9",
        "## Rig on the emulator",
        "## Looming",
        "## Cue integration",
    ):
        assert heading in md, heading
    assert md.count("### Fig. 3.8") == 2 and md.count("### Table 3.1") == 2 and md.count("### Table 3.2") == 2
    assert "### Table 3.3" in md and "### Table 3.4" in md
    assert not re.search(r"\bnan\b", md, re.IGNORECASE)
    assert rep["hardware"]["cores"] >= 1 and rep["wall_s"] > 0
    ig = rep["parts"]["integrated"]  # composed from the seed's stereo, parallax and looming runs
    assert ig["series"] == ["stereo", "parallax", "looming", "fused"] and set(ig["classes"]) >= {"horizontal", "bars"}
