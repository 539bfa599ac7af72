"""A finished study run that lost client replies (an error reply, no reply) is not taken as a result; an update the
server rejected on purpose is not a lost reply. The pilot's FLTP-DR seed-101 log is the real case: a Ray worker
killed for memory in round 12, and the actor's later messages failing in every round after it."""

from __future__ import annotations

from pathlib import Path

from fltp_flower.experiments.resume import lost_replies
from fltp_flower.recording.mcap_log import RoundLog

REPO = Path(__file__).resolve().parents[1]
PILOT = REPO / "docs" / "logs" / "pilot-fleet"


def test_the_pilot_run_hit_by_the_memory_monitor_is_flagged_and_the_clean_one_is_not() -> None:
    lost = lost_replies(PILOT / "fltp-dr-seed101-96488906.mcap")
    assert lost[0] == (12, "train", 1)
    assert [r for r, phase, _ in lost if phase == "train"] == list(range(12, 25))
    assert max(n for _, phase, n in lost if phase == "query") >= 40  # most of the 50 clients' selection values
    assert lost_replies(REPO / "experiments" / "decisive" / "fleet" / "random" / "seed101-8c54fb46.mcap") == []


def test_a_rejected_update_is_not_a_lost_reply_but_a_timeout_is(tmp_path: Path) -> None:
    with RoundLog(tmp_path / "rounds.mcap") as log:
        log.log("/fl/run", {"config": {"strategy": "fltp-dr"}, "versions": {}, "seed": 0})
        log.log("/fl/round/failures", {"round": 1, "phase": "train", "failures": [
            {"id": 3, "reason": "update norm 40.1 exceeds the bound 10"}]})
        log.log("/fl/round/failures", {"round": 2, "phase": "query", "failures": [
            {"id": 3, "reason": "update norm 40.1 exceeds the bound 10"},
            {"id": 4, "reason": "no reply before the timeout"}, {"id": 5, "reason": "error 0: ClientApp raised"}]})
    assert lost_replies(tmp_path / "rounds.mcap") == [(2, "query", 2)]
