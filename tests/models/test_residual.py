"""The retrieval-residual planner starts exactly at the retrieval floor."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from loaders.collate import collate_episodes
from loaders.dataset import EpisodeDataset
from models.predictors import RetrievalPredictor, RetrievalQuery
from models.residual import RETRIEVED_KEY, attach_retrieved
from models.smsp import build_model
from tests.models.test_evaluate import corpus, with_train  # noqa: F401  (fixtures)
from tests.models.test_model import small_config

torch.set_num_threads(1)


def _residual_config(**kw):
    return small_config(
        decoding="parallel", head="waypoints", retrieval_residual=True, image_size=(32, 32), **kw
    )


@pytest.mark.filterwarnings("ignore:.*no manifest.json")
def test_an_untrained_residual_model_plans_the_retrieved_path(with_train):  # noqa: F811
    index = RetrievalPredictor(with_train, "train")
    data = EpisodeDataset(with_train, "test", image_size=(32, 32))
    batch = attach_retrieved(collate_episodes([data[i] for i in range(len(data))]), index)
    expected = np.stack(
        [
            index.retrieved_path(RetrievalQuery(e, f, s.tolist(), r, 80))[1:]
            for e, f, s, r in zip(
                batch["episode_id"],
                batch["formula"],
                batch["start_pose"],
                batch["regions"],
                strict=True,
            )
        ]
    )
    assert np.allclose(batch[RETRIEVED_KEY].numpy(), expected, atol=1e-5)
    for k in (1, 3):
        model = build_model("smsp", _residual_config(candidates=k), seed=0)
        out = model.generate(batch)
        # The relocated experts keep within the limits, so clipping leaves them unchanged.
        assert torch.allclose(out.trajectory[..., :2], batch[RETRIEVED_KEY][..., :2], atol=1e-3)


@pytest.mark.filterwarnings("ignore:.*no manifest.json")
def test_training_items_never_retrieve_themselves(with_train):  # noqa: F811
    index = RetrievalPredictor(with_train, "train")
    data = EpisodeDataset(with_train, "train", image_size=(32, 32))
    item = data[0]
    query = RetrievalQuery(
        item["episode_id"], item["formula"], item["start_pose"].tolist(), item["regions"], 80
    )
    own = index.retrieved_path(query)
    other = index.retrieved_path(query, leave_out=True)
    assert np.allclose(own[1:], item["trajectory"].numpy(), atol=1e-5)
    assert not np.allclose(other, own)


def test_a_residual_model_needs_the_waypoints_head():
    with pytest.raises(ValueError, match="waypoints"):
        small_config(retrieval_residual=True)
