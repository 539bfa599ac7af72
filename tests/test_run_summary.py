"""The end-of-run summary, from a round log written and read back with the project's MCAP writer and reader."""

from __future__ import annotations

from pathlib import Path

from fltp_flower.recording.mcap_log import RoundLog, read_log
from fltp_flower.serverapp.summary import run_summary


def _metrics(ade: float) -> dict[str, float]:
    return {"minADE": ade, "minFDE": 2 * ade, "MR": 0.5, "minADE/E": ade}


def test_summary_puts_constant_velocity_beside_every_round(tmp_path: Path) -> None:
    out = tmp_path / "run"
    with RoundLog(out / "rounds.mcap") as log:
        log.log("/fl/run", {"config": {"strategy": "fltp-dr", "model": "hivt-64", "val-size": 60, "init": "", "nu": 1},
                            "versions": {}, "seed": 4})
        log.log("/fl/clients", {"clients": [{"id": c, "num_examples": 9, "kappa_mean": 1.0, "city": "MIA"}
                                            for c in range(10)]})
        log.log("/fl/round/eval", {"round": 0, "metrics": {**_metrics(9.5), "cv/minADE": 4.5, "cv/minFDE": 9.25,
                                                           "cv/MR": 0.875}})
        for r, ade in ((1, 6.0), (2, 3.25)):
            log.log("/fl/round/selection", {"round": r, "strategy": "fltp-dr", "selected": [7, r, 5],
                                            "rules": [{"id": 7, "rule": "top-complexity"},
                                                      {"id": r, "rule": "top-loss"}, {"id": 5, "rule": "top-loss"}]})
            log.log("/fl/round/eval", {"round": r, "metrics": _metrics(ade)})
    lines = run_summary(read_log(out / "rounds.mcap"), out).splitlines()
    assert "10 clients" in lines[0] and "constant velocity (CV)" in lines[0] and "60 validation scenes" in lines[0]
    assert lines[1].split() == ["round", "minADE", "minFDE", "MR", "CV", "minADE", "CV", "minFDE", "CV", "MR",
                                "selected:", "client", "rule"]
    assert lines[2].split() == ["0", "9.500", "19.000", "0.500", "4.500", "9.250", "0.875", "start:", "random",
                                "(seed", "4)"]
    assert lines[3].split()[:7] == ["1", "6.000", "12.000", "0.500", "4.500", "9.250", "0.875"]
    assert lines[3].endswith("7 top-complexity, 1 top-loss, 5 top-loss")
    assert lines[4].endswith("7 top-complexity, 2 top-loss, 5 top-loss")
    assert lines[5] == ("[fltp] after round 2 the model beats constant velocity: minADE 3.250 m vs 4.500 m, "
                        "minFDE 6.500 m vs 9.250 m")
    assert lines[6] == ("[fltp] over rounds 1-2 the global model improved: minADE 9.500 -> 3.250 m (-6.250, -66 %), "
                        "minFDE 19.000 -> 6.500 m (-12.500, -66 %)")
    # the repeated choices, explained: 7 by complexity and 5 by loss in both rounds (1 and 2 took turns)
    assert lines[7].startswith("[fltp] client 7 was chosen by top-complexity in all 2 rounds: ")
    assert lines[7].endswith("κ̄_c is reported once and does not change, so the nu = 1 pick(s) by complexity repeat")
    assert lines[8] == "[fltp] client 5 was chosen by top-loss in all 2 rounds: its loss under the global model stayed among the largest"
    assert lines[9] == f"[fltp] open the recording: fltp viz open {out}"
    assert lines[10] == f"[fltp] plot the curves:    fltp viz curves {out} -o {out / 'curves.png'}"


def test_summary_without_a_baseline_or_evaluation(tmp_path: Path) -> None:
    """A log from before `cv/*` was recorded, and rounds that were not evaluated (eval-interval > 1)."""
    out = tmp_path / "run"
    with RoundLog(out / "rounds.mcap") as log:
        log.log("/fl/run", {"config": {"init": "builtin:hivt-64"}, "versions": {}, "seed": 0})
        log.log("/fl/round/eval", {"round": 0, "metrics": _metrics(1.0)})
        log.log("/fl/round/selection", {"round": 1, "strategy": "fltp", "selected": [3],
                                        "rules": [{"id": 3, "rule": "uniform"}]})
    lines = run_summary(read_log(out / "rounds.mcap"), out).splitlines()
    assert lines[2].split() == ["0", "1.000", "2.000", "0.500", "-", "-", "-", "start:", "builtin:hivt-64"]
    assert lines[3].split() == ["1", "-", "-", "-", "-", "-", "-", "3", "uniform"]
    assert not any("beats" in line for line in lines)
