"""Per-decision records of a test set and the c_v split by the ego's motion."""

import math

import numpy as np
import pytest
import torch

from rpf_torchrl.config import EvaluationConfig
from rpf_torchrl.envs import OBS_FEATURES, IntersectionConfig, IntersectionEnv
from rpf_torchrl.evaluation import Episodes, TestSet
from rpf_torchrl.modules import EnsembleQNetwork


def _episodes(cv_TN, speed_TN):
    cv_TN, speed_TN = np.asarray(cv_TN, float), np.asarray(speed_TN, float)
    n = cv_TN.shape[1]
    zeros = np.zeros(n, bool)
    return Episodes(returns=np.zeros(n), goal=zeros, collision=zeros, timeout=zeros, fallback_any=zeros,
                    length=(~np.isnan(cv_TN)).sum(0), cv_TN=cv_TN, fallback_TN=np.zeros(cv_TN.shape, bool),
                    action_TN=np.zeros(cv_TN.shape, int), ego_speed_TN=speed_TN)


def test_cv_by_ego_motion_splits_the_decisions_by_speed():
    nan = math.nan
    # two episodes; the second ends after 2 decisions; the ego stands (0.5 m/s) at two decisions
    eps = _episodes([[0.1, 0.2], [0.3, 0.9], [0.05, nan]], [[10.0, 9.0], [0.5, 0.0], [12.0, nan]])
    m = eps.cv_by_ego_motion(stopped_below=1.0, top=20)
    assert m["stopped"]["share"] == pytest.approx(2 / 5)
    assert m["stopped"]["cv_mean"] == pytest.approx(0.6)
    assert m["moving"]["cv_mean"] == pytest.approx((0.1 + 0.2 + 0.05) / 3)
    assert m["moving"]["cv_p99"] == pytest.approx(np.percentile([0.1, 0.2, 0.05], 99))
    assert m["top20pct_share_stopped"] == 1.0  # the highest c_v (0.9) was decided standing
    moving = eps.cv_by_ego_motion(stopped_below=0.1, top=20)  # only the 0.0 m/s decision counts as standing
    assert moving["stopped"]["share"] == pytest.approx(1 / 5) and moving["top20pct_share_stopped"] == 1.0


def test_cv_by_ego_motion_of_a_group_without_decisions_is_nan():
    m = _episodes([[0.1, 0.2]], [[5.0, 6.0]]).cv_by_ego_motion()
    assert m["stopped"]["share"] == 0.0 and math.isnan(m["stopped"]["cv_mean"])
    assert m["top1pct_share_stopped"] == 0.0


def test_test_set_records_the_ego_speed_of_every_decision():
    env_cfg, eval_cfg = IntersectionConfig(), EvaluationConfig(num_episodes=6)
    torch.manual_seed(0)
    eps = TestSet(env_cfg, eval_cfg).run(EnsembleQNetwork(num_members=3))
    assert eps.ego_speed_TN.shape == eps.cv_TN.shape
    assert np.array_equal(np.isnan(eps.ego_speed_TN), np.isnan(eps.cv_TN))  # NaN exactly after the end
    first = IntersectionEnv(env_cfg, batch_size=[6], seed=eval_cfg.seed).reset()["observation"]
    expected = first[:, OBS_FEATURES.index("v_e")].numpy() * env_cfg.obs_speed_scale
    np.testing.assert_allclose(eps.ego_speed_TN[0], expected, rtol=1e-6)
    speeds = eps.ego_speed_TN[~np.isnan(eps.ego_speed_TN)]
    assert (speeds >= 0).all() and speeds.max() <= env_cfg.obs_speed_scale
    assert len(np.unique(np.round(speeds, 3))) > 3  # the speed changes within the episodes
