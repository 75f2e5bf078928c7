"""The paper's claims as data (evaluation/paper_claims.toml): loaded, validated, and the report's
"what reproduces" rows follow the file."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from anklebot_hil.evaluation import claims, study_stats, synthetic

_OBS = synthetic.synthetic_observations(seed=3, models=("interaction",))
_ST = study_stats.analyze(_OBS, "interaction")


def _write(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "claims.toml"
    p.write_text(body, encoding="utf-8")
    return p


def test_packaged_claims_give_one_row_each_in_file_order():
    cs = claims.load()
    rows = claims.evaluate(cs, _ST, _OBS)
    assert len(cs) == 25 and len(rows) == 25  # seed 3 has lag data for all three: the ratio row too
    assert rows[0].claim == "KF median NRMSE sine passive = 0.1792 (criterion: within ±25%)"
    assert rows[0].source == "Sec. 4 (Fig. 6a)"  # from paper_values.KF_MEDIAN_NRMSE
    assert [r.claim for r in rows[-3:]] == [
        "Dunn: KF and KF-M differ",
        "Dunn: GMO and KF-M differ",
        "Dunn: KF and GMO do not differ",
    ]
    assert claims.stated_ranking(cs, 2, "passive") == ["best KF", "worst KF-M"]


def test_editing_the_file_changes_the_verdict(tmp_path):
    """The criterion lives in the data: KF's sine-passive median on this frame is ~0.19 (paper 0.1792),
    within ±25 % but not within ±1 %; a Dunn pair expected the other way flips its row."""
    body = (
        '[[claim]]\nkind = "kf_median"\nclaim = "KF {trajectory} {mode} ±{rel_tol:.0%}"\n'
        'trajectory = "sine"\nmode = "passive"\nrel_tol = {tol}\n\n'
        '[[claim]]\nkind = "dunn"\nclaim = "Dunn {a} {b}"\na = "KF"\nb = "GMO"\nsignificant = {sig}\n'
    )
    wide = claims.evaluate(
        claims.load(_write(tmp_path, body.replace("{tol}", "0.25").replace("{sig}", "false"))), _ST, _OBS
    )
    tight = claims.evaluate(
        claims.load(_write(tmp_path, body.replace("{tol}", "0.01").replace("{sig}", "true"))), _ST, _OBS
    )
    assert [(r.claim, r.status) for r in wide] == [
        ("KF sine passive ±25%", claims.REPRODUCES),
        ("Dunn KF GMO", claims.REPRODUCES),
    ]
    assert [(r.claim, r.status) for r in tight] == [
        ("KF sine passive ±1%", claims.DOES_NOT),
        ("Dunn KF GMO", claims.DOES_NOT),
    ]
    med = float(re.match(r"([0-9.]+)", wide[0].ours).group(1))
    assert 0.01 * 0.1792 < abs(med - 0.1792) <= 0.25 * 0.1792


@pytest.mark.parametrize(
    ("entry", "expect"),
    [
        (
            'kind = "rank"\nclaim = "x"\nposition = "best"\nestimator = "KF"\n'
            'experiment = 4\nmode = "passive"',
            "claim 1 (kind 'rank'): (4, passive) is not a study condition; allowed: (1, passive), ",
        ),
        (
            'kind = "dunn"\nclaim = "x"\na = "KF"\nb = "EKF"\nsignificant = true',
            "claim 1 (kind 'dunn'): field 'b' = 'EKF': not one of the paper's estimators KF, GMO, KF-M",
        ),
        (
            'kind = "kf_median"\nclaim = "x"\ntrajectory = "sine"\nmode = "passive"\nrel_tol = 1.5',
            "claim 1 (kind 'kf_median'): field 'rel_tol' = 1.5: Input should be less than 1",
        ),
        (
            'kind = "guess"\nclaim = "x"',
            "claim 1 (kind 'guess'): field 'kind': Input tag 'guess' found using 'kind' does not match",
        ),
        (
            'kind = "kruskal"\nclaim = "KW {verdict}"\nsignificant = true',
            "claim 1 (kind 'kruskal'): the claim text names 'verdict', not a field of this kind",
        ),
    ],
)
def test_bad_claim_is_one_line_naming_file_claim_field_and_value(tmp_path, entry, expect):
    p = _write(tmp_path, f"[[claim]]\n{entry}\n")
    with pytest.raises(ValueError) as err:
        claims.load(p)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{p}: {expect}")
