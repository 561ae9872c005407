"""What makes training fast and changes nothing it computes: no views decoded for a model
that reads none, items cached in memory, the optimiser's multi-tensor update."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch
from test_model import make_batch, small_config

import loaders.dataset as dataset_module
from loaders.item_cache import CachedItems
from loaders.testing import write_corpus
from models.cli import build_parser
from models.config import RunConfig, TrainConfig
from models.predictors import ModelPredictor
from models.smsp import build_model
from models.train import make_optimizer, open_split, parameter_groups, reads_images, train
from models.train import train_step as one_step

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """train: 6 JPEG episodes (4 views, 96x144); val: 2."""
    return write_corpus(tmp_path_factory.mktemp("speed"), {"train": 6, "val": 2}, seed=4)


def _config(encoder: str = "images", **train_kw) -> RunConfig:
    kw = dict(batch_size=2, max_steps=6, lr=1e-3, log_every=1, val_every=3, val_batches=1)
    kw.update(train_kw)
    model = small_config(encoder=encoder)
    return RunConfig(name="test", model=model, train=TrainConfig(seed=2, **kw))  # type: ignore[arg-type]


def test_a_geometry_model_trains_on_batches_without_images(corpus: Path, monkeypatch) -> None:
    def no_decoding(*args, **kwargs):
        raise AssertionError("a view was decoded")

    monkeypatch.setattr(dataset_module, "decode_rgb", no_decoding)
    cfg = _config("geometry")
    assert not reads_images(cfg.model)
    data = open_split(corpus, "train", cfg)
    assert data is not None and not data.images
    from loaders import collate_episodes

    batch = collate_episodes([data[0], data[1]])
    assert "images" not in batch
    model = build_model("smsp", cfg.model, seed=0)
    gen = torch.Generator().manual_seed(0)
    loss = one_step(model, batch, make_optimizer(model, cfg), cfg, 0.5, 1.0, gen)
    assert torch.isfinite(loss.total)
    images = open_split(corpus, "train", _config("images"))
    assert images is not None and images.images and reads_images(_config().model)


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    for row in rows:
        row.pop("samples_per_s")
    return rows


@pytest.mark.parametrize("encoder", ["images", "geometry"])
def test_training_with_cached_items_is_the_same_run(corpus: Path, tmp_path: Path, encoder) -> None:
    cfg = _config(encoder)
    runs = {}
    for cache in (False, True):
        run = tmp_path / f"cache-{cache}"
        train(corpus, "smsp", cfg, run, progress=False, cache_items=cache)
        runs[cache] = run
    assert _rows(runs[True]) == _rows(runs[False])
    a = torch.load(runs[True] / "checkpoints" / "last.pt", weights_only=True)["model"]
    b = torch.load(runs[False] / "checkpoints" / "last.pt", weights_only=True)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    if encoder == "geometry":  # the evaluator reads no view for it either
        predictor = ModelPredictor(runs[True] / "checkpoints" / "last.pt")
        ds, _ = predictor._dataset_index(Path(corpus / "val" / "val_000000.mcap"))
        assert not ds.images


def test_training_with_workers_serves_the_cache_filled_first(corpus: Path, tmp_path, monkeypatch):
    filled = []
    fill = CachedItems.fill

    def counting_fill(self):
        filled.append(len(self))
        return fill(self)

    monkeypatch.setattr(CachedItems, "fill", counting_fill)
    cfg = _config("geometry", num_workers=1, max_steps=3)
    train(corpus, "smsp", cfg, tmp_path / "w", progress=False, cache_items=True)
    plain = _config("geometry", max_steps=3)
    train(corpus, "smsp", plain, tmp_path / "p", progress=False, cache_items=False)
    assert filled == [6]
    assert _rows(tmp_path / "w") == _rows(tmp_path / "p")


def test_the_multi_tensor_update_gives_the_same_weights() -> None:
    cfg = _config()
    batch = make_batch(2, seed=3)
    weights = []
    for foreach in (False, True):
        model = build_model("smsp", cfg.model, seed=0)
        opt = torch.optim.AdamW(parameter_groups(model, cfg), betas=cfg.train.betas)
        if foreach:
            opt = make_optimizer(model, cfg)
            assert all(g["foreach"] for g in opt.param_groups)
        gen = torch.Generator().manual_seed(0)
        for tf in (1.0, 0.5, 0.5):
            one_step(model, batch, opt, cfg, tf, 1.0, gen)
        weights.append(model.state_dict())
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_the_cli_caches_items_unless_told_not_to() -> None:
    parser = build_parser()
    assert parser.parse_args(["train", "x"]).cache_items is True
    assert parser.parse_args(["train", "x", "--no-cache-items"]).cache_items is False
