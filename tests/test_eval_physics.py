"""eval pacer / system: the settings and the measures, on tiny runs."""
import numpy as np
import torch

from trace_pace_addon.evaluation import pacer


def test_eval_pacer_reports_grazes_and_the_judges_reward():
    torch.set_num_threads(1)
    options = pacer.PacerEvalOptions(agents=3, seconds=1.0, scenes=1, settings=("crowd",), plans=("procedural",))
    rows = pacer.run(options, progress=lambda _: None)
    assert [(r["plans"], r["motion"]) for r in rows] == [("procedural", "physics")]
    row = rows[0]
    assert 0.0 <= row["touched"] <= row["grazed"] <= 1.0 and np.isfinite(row["discrim"])
    text = pacer.table(rows, options, "eval pacer")
    assert "| grazed |" in text and f"{row['discrim']:.3f} (2.320)" in text


def test_eval_settings_take_the_planners_clearance():
    setting = pacer.make_setting("crowd", 5, 2.0, np.random.default_rng(0), radius=0.45)
    assert np.allclose(setting.scene.radii(), 0.45)
    with np.testing.assert_raises(ValueError):
        pacer.PacerEvalOptions(radius=0.8).check()
