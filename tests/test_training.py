"""Local training, evaluation, selection values and the central trainer on real samples of the built-in city."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

from fltp_flower.central import CentralConfig, load_checkpoint, train_central
from fltp_flower.corpus import metadata, open_corpus, samples
from fltp_flower.data.errors import DataError
from fltp_flower.models.hivt import targets_in_agent_frame
from fltp_flower.models.metrics import MetricSums, per_scene_metrics
from fltp_flower.models.registry import model_family
from fltp_flower.training import TrainConfig, batches, evaluate, selection_values, train_local


@pytest.fixture(scope="module")
def tiny_corpus(tmp_path_factory: pytest.TempPathFactory):
    """The built-in tiny city, generated once for this module in its own data home."""
    mp = pytest.MonkeyPatch()
    mp.setenv("FLTP_DATA_HOME", str(tmp_path_factory.mktemp("data")))
    yield open_corpus("synthetic:tiny")
    mp.undo()


@pytest.fixture(scope="module")
def tiny(tiny_corpus) -> tuple[list[dict], list[dict]]:
    corpus = tiny_corpus
    meta = metadata(corpus)
    suburb = meta[meta["city"] == "SUBURB"]
    family = model_family("hivt-64")
    train = samples(corpus, family, suburb[suburb["split"] == "train"]["seq_id"].tolist()[:6], "train")
    val = samples(corpus, family, suburb[suburb["split"] == "val"]["seq_id"].tolist()[:4], "val")
    return train, val


def _model(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return model_family("hivt-64").build(dropout=0.1)


def test_train_local_is_deterministic_and_reports_scalars(tiny) -> None:
    family = model_family("hivt-64")
    a, b = _model(), _model()
    cfg = TrainConfig(epochs=2, batch_size=4, lr=1e-3)
    ra = train_local(family, a, tiny[0], cfg, seed=7)
    rb = train_local(family, b, tiny[0], cfg, seed=7)
    assert ra.num_examples == 6 and ra.steps == 4 and ra.loss == pytest.approx(rb.loss)
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0)
    c = _model()
    train_local(family, c, tiny[0], cfg, seed=8)  # another seed: another order and dropout
    assert any(not torch.equal(pa, pc) for pa, pc in zip(a.parameters(), c.parameters()))


def test_shuffled_batches_cover_every_sample_once(tiny) -> None:
    family = model_family("hivt-64")
    seen = [s for b in batches(family, tiny[0], 4, shuffle=True, seed=3) for s in b["seq_id"]]
    assert sorted(seen) == sorted(s["seq_id"] for s in tiny[0])
    again = [s for b in batches(family, tiny[0], 4, shuffle=True, seed=3) for s in b["seq_id"]]
    assert seen == again


def test_selection_values_are_scene_means_under_the_given_weights(tiny) -> None:
    family, model = model_family("hivt-64"), _model()
    got = selection_values(family, model, tiny[1], batch_size=3)
    model.eval()
    with torch.no_grad():  # reference: per scene, one at a time
        per = [per_scene_metrics(*_target(family, model, [s])) for s in tiny[1]]
        losses = [float(family.loss(model, family.collate([s]))) for s in tiny[1]]
    assert got["num-examples"] == 4
    assert got["nll"] == pytest.approx(sum(float(p["NLL"][0]) for p in per) / 4, rel=1e-5)
    assert got["au"] == pytest.approx(sum(float(p["AU"][0]) for p in per) / 4, rel=1e-5)
    # the loss is a batch mean over agents, so its scene-weighted mean differs from the per-scene mean only
    # through batching; with one batch per scene it is the per-scene mean
    single = selection_values(family, model, tiny[1], batch_size=1)
    assert single["loss"] == pytest.approx(sum(losses) / 4, rel=1e-5)


def _target(family, model, chunk):
    pred = family.predict_target(model, family.collate(chunk))
    return pred.loc, pred.scale, pred.prob, pred.y, pred.valid


def test_evaluate_reports_overall_and_per_stratum(tiny) -> None:
    family, model = model_family("hivt-64"), _model()
    metrics = evaluate(family, model, tiny[1], batch_size=2, strata=["E", "E", "H", "H"])
    assert {"minADE", "minFDE", "MR", "NLL", "brierMinFDE", "AU", "minADE/E", "minADE/H"} <= set(metrics)
    assert "minADE/M" not in metrics
    assert metrics["minADE"] == pytest.approx((metrics["minADE/E"] + metrics["minADE/H"]) / 2, rel=1e-6)


def test_central_trainer_resumes_to_the_same_result(tiny, tmp_path: Path) -> None:
    family = model_family("hivt-64")
    cfg = CentralConfig(epochs=2, batch_size=3, lr=1e-3, seed=1)
    straight = train_central(family, tiny[0], tiny[1], None, cfg, tmp_path / "a", progress=False)
    first = CentralConfig(epochs=1, batch_size=3, lr=1e-3, seed=1, t_max=2)
    train_central(family, tiny[0], tiny[1], None, first, tmp_path / "b", progress=False)
    resumed = train_central(family, tiny[0], tiny[1], None, CentralConfig(epochs=2, batch_size=3, lr=1e-3, seed=1),
                            tmp_path / "b", resume=True, progress=False)
    assert resumed == pytest.approx(straight, rel=1e-6)
    rows = list(csv.DictReader((tmp_path / "b" / "metrics.csv").open()))
    assert [r["epoch"] for r in rows] == ["1", "2"]
    _, model = load_checkpoint(tmp_path / "b" / "best.pt", model_family)
    assert sum(p.numel() for p in model.parameters()) == 653_369


def test_central_resume_refuses_other_settings_and_redoes_a_row_past_the_checkpoint(tiny, tmp_path: Path) -> None:
    family = model_family("hivt-64")
    first = CentralConfig(epochs=1, batch_size=3, lr=1e-3, seed=1, t_max=2)
    train_central(family, tiny[0], tiny[1], None, first, tmp_path, progress=False)
    with pytest.raises(DataError, match=r"last\.pt.*other settings \(lr\)"):
        train_central(family, tiny[0], tiny[1], None, CentralConfig(epochs=2, batch_size=3, lr=2e-3, seed=1),
                      tmp_path, resume=True, progress=False)
    with pytest.raises(DataError, match="cosine period"):
        train_central(family, tiny[0], tiny[1], None, CentralConfig(epochs=3, batch_size=3, lr=1e-3, seed=1),
                      tmp_path, resume=True, progress=False)
    metrics = tmp_path / "metrics.csv"
    lines = metrics.read_text().splitlines()
    fake = "2" + lines[1][1:]  # a row of epoch 2 written just before a kill, its checkpoint never saved
    metrics.write_text("\r\n".join([*lines, fake]) + "\r\n")
    train_central(family, tiny[0], tiny[1], None, CentralConfig(epochs=2, batch_size=3, lr=1e-3, seed=1), tmp_path,
                  resume=True, progress=False)
    rows = list(csv.DictReader(metrics.open()))
    assert [r["epoch"] for r in rows] == ["1", "2"]
    assert ",".join(rows[0].values()) == lines[1] and ",".join(rows[1].values()) != fake


def test_hpnet_trains_and_answers_queries_through_the_shared_loop(tiny_corpus) -> None:
    """HPNet goes through the same train_local / selection_values / evaluate as HiVT (its batches carry
    num_graphs): finite loss, weights moved, per-scene values."""
    corpus = tiny_corpus
    meta = metadata(corpus)
    family = model_family("hpnet-small")
    train = samples(corpus, family, meta[meta["split"] == "train"]["seq_id"].tolist()[:3], "train")
    torch.manual_seed(0)
    model = family.build(dropout=0.1)
    before = [p.detach().clone() for p in model.parameters()]
    result = train_local(family, model, train, TrainConfig(epochs=1, batch_size=2, lr=1e-3), seed=1)
    assert result.num_examples == 3 and result.steps == 2 and torch.isfinite(torch.tensor(result.loss))
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters()))
    values = selection_values(family, model, train, batch_size=2)
    assert all(torch.isfinite(torch.tensor(float(values[k]))) for k in ("loss", "nll", "au"))
    assert torch.isfinite(torch.tensor(evaluate(family, model, train, batch_size=2)["minADE"]))


def _separate_losses(family, model, chunks) -> list[float]:
    """`family.loss` on each chunk, with its own forward pass."""
    with torch.no_grad():
        return [float(family.loss(model, family.collate(chunk))) for chunk in chunks]


@pytest.mark.parametrize("name", ["hivt-64", "hpnet-small"])
def test_loss_query_runs_the_model_once_per_batch_with_the_two_pass_values(tiny_corpus, name: str) -> None:
    """selection_values takes loss and prediction from one forward pass; in eval mode they equal, bit for bit,
    what `loss` and `predict_target` give on their own (so a run's selections do not change)."""
    meta = metadata(tiny_corpus)
    family = model_family(name)
    data = samples(tiny_corpus, family, meta[meta["split"] == "train"]["seq_id"].tolist()[:4], "train")
    torch.manual_seed(0)
    model = family.build(dropout=0.1).eval()
    calls = []
    hook = model.register_forward_hook(lambda *_: calls.append(1))
    got = selection_values(family, model, data, batch_size=2)
    assert len(calls) == 2  # 4 scenes in batches of 2
    hook.remove()
    losses = _separate_losses(family, model, [data[:2], data[2:]])
    assert got["loss"] == (losses[0] * 2 + losses[1] * 2) / 4
    sums = MetricSums()  # NLL and AU from a separate forward pass per batch
    with torch.no_grad():
        for chunk in (data[:2], data[2:]):
            batch = family.collate(chunk)
            if name.startswith("hpnet"):  # the model's own target read-out, not the family's
                loc, scale, prob = model.predict_target(batch)
                target = family.predict_target(model, batch)
                y, valid = target.y, target.valid
            else:
                y_hat, pi = model(batch)
                idx = batch["agent_index"]
                loc, scale = y_hat[:, idx, :, :2].transpose(0, 1), y_hat[:, idx, :, 2:].transpose(0, 1)
                prob = torch.softmax(pi[idx], dim=-1)
                y, valid = targets_in_agent_frame(batch)[idx], ~batch["padding_mask"][idx, 20:]
            sums.update(loc, scale, prob, y, valid)
    separate = sums.compute()
    assert got["nll"] == separate["NLL"] and got["au"] == separate["AU"]


def _drift(model: torch.nn.Module, start: list[torch.Tensor]) -> float:
    return float(sum(torch.sum((p.detach() - s) ** 2) for p, s in zip(model.parameters(), start)) ** 0.5)


@pytest.mark.parametrize("name", ["hivt-64", "hpnet-small"])
def test_fedprox_proximal_term_holds_local_training_near_the_global_model(tiny_corpus, name: str) -> None:
    """mu = 0 is plain local training, bit for bit; a large mu keeps the weights nearer where they started (the
    global model), with the same reported-loss definition (the term is not part of the reported loss)."""
    meta = metadata(tiny_corpus)
    family = model_family(name)
    train = samples(tiny_corpus, family, meta[meta["split"] == "train"]["seq_id"].tolist()[:4], "train")
    results, drifts, models = {}, {}, {}
    for mu in (None, 0.0, 100.0):
        torch.manual_seed(0)
        model = family.build(dropout=0.1)
        start = [p.detach().clone() for p in model.parameters()]
        cfg = TrainConfig(epochs=2, batch_size=2, lr=3e-3) if mu is None else \
            TrainConfig(epochs=2, batch_size=2, lr=3e-3, proximal_mu=mu)
        results[mu] = train_local(family, model, train, cfg, seed=3)
        drifts[mu], models[mu] = _drift(model, start), model
    for a, b in zip(models[None].parameters(), models[0.0].parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert 0 < drifts[100.0] < drifts[0.0]
    assert torch.isfinite(torch.tensor(results[100.0].loss))


def test_proximal_term_is_half_mu_times_the_squared_distance() -> None:
    from fltp_flower.training import proximal_term

    model = torch.nn.Linear(3, 2)
    term = proximal_term(model, mu=0.4)
    assert float(term()) == 0.0
    with torch.no_grad():
        model.weight += 1.0  # 6 entries moved by 1
    assert float(term()) == pytest.approx(0.5 * 0.4 * 6)
    term().backward()
    torch.testing.assert_close(model.weight.grad, torch.full((2, 3), 0.4))
