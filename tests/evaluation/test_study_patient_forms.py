"""``study --patient-forms``: one session per form on the same seeds, the patient_form column, the tables."""

from __future__ import annotations

import pandas as pd
import pytest
from typer.testing import CliRunner

from anklebot_hil.app.cli import app
from anklebot_hil.app.study import SessionSpec, run_session, study_specs
from anklebot_hil.device.profile import DEFAULT_PROFILE
from anklebot_hil.evaluation.patient_forms import forms_section, ratios


def test_specs_per_form_share_the_seeds_of_the_default_study() -> None:
    plain = study_specs([1, 2], [1, 3], 4, None)
    forms = study_specs([1, 2], [1, 3], 4, None, ["tracking", "tremor"])
    assert [s.seed for s in forms] == [s.seed for s in plain] * 2
    assert [s.key for s in plain] == ["user1_exp1", "user1_exp3", "user2_exp1", "user2_exp3"]
    assert forms[0].key == "user1_exp1_tracking" and forms[-1].key == "user2_exp3_tremor"


def test_session_of_a_form_runs_that_patient_and_labels_its_rows() -> None:
    spec = SessionSpec(1, 1, 11, 9.0)
    plain = run_session(str(DEFAULT_PROFILE), spec, 2000.0, 1.0, None)
    tracking = run_session(str(DEFAULT_PROFILE), SessionSpec(1, 1, 11, 9.0, "tracking"), 2000.0, 1.0, None)
    tremor = run_session(str(DEFAULT_PROFILE), SessionSpec(1, 1, 11, 9.0, "tremor"), 2000.0, 1.0, None)
    assert "patient_form" not in plain["observations"][0]  # the default study's file is unchanged
    assert {o["patient_form"] for o in tracking["observations"]} == {"tracking"}
    # the profile's own form (tracking) named explicitly: the same numbers as the default study
    assert [o["nrmse"] for o in tracking["observations"]] == [o["nrmse"] for o in plain["observations"]]
    assert [o["nrmse"] for o in tremor["observations"]] != [o["nrmse"] for o in plain["observations"]]
    assert tremor["key"] == "user1_exp1_tremor"


def _obs() -> pd.DataFrame:
    rows = []
    for form, sakf in (("tracking", 0.05), ("bursts", 0.09)):
        for user in (1, 2):
            for est, v in (("KF", 0.2), ("GMO", 0.1), ("KF-M", 0.3), ("SAKF", sakf)):
                rows.append(
                    {
                        "user": user,
                        "experiment": 1,
                        "trajectory": "sine",
                        "mode": "cooperative",
                        "estimator": est,
                        "model": "interaction",
                        "nrmse": v * user,
                        "lag_s": 0.0,
                        "patient_form": form,
                    }
                )
    return pd.DataFrame(rows)


def test_ratio_to_best_paper_observer_per_form_and_condition() -> None:
    rt = ratios(_obs(), ["tracking", "bursts"])
    assert rt["best_paper"].tolist() == ["GMO", "GMO"]
    assert rt["ratio"].tolist() == pytest.approx([0.5, 0.9])  # medians 0.075/0.15 and 0.135/0.15
    text = "\n".join(forms_section(_obs(), ["tracking", "bursts"], "figures/x.png"))
    assert "### tracking" in text and "### bursts" in text
    assert "| bursts | 0.90 |" in text


def test_study_cli_refuses_an_unknown_form_before_running() -> None:
    res = CliRunner().invoke(app, ["study", "--patient-forms", "tracking,wobbly", "--no-logs"])
    assert res.exit_code == 2
    assert "--patient-forms 'tracking,wobbly': unknown form wobbly (one of tracking, spastic" in res.output


def test_flags_table_names_each_flag_and_its_sessions_per_form() -> None:
    from anklebot_hil.evaluation.patient_forms import flags_section

    flags = {
        "user1_exp1_tracking": [],
        "user2_exp1_tracking": [],
        "user1_exp1_clonus": ["VELOCITY_LIMIT"],
        "user2_exp3_clonus": ["VELOCITY_LIMIT", "TORQUE_SAT"],
    }
    text = "\n".join(flags_section(["tracking", "clonus"], flags))
    assert "| tracking | 2 | none |" in text
    assert "| clonus | 2 | TORQUE_SAT: user2_exp3; VELOCITY_LIMIT: user1_exp1, user2_exp3 |" in text
