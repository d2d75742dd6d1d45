"""The search estimators' NEES and NIS bands on seeded runs (slow: 12 recorded episodes, 48 Monte-Carlo runs).

AICON's fold (the paper's, the default graph) against the consistent configuration
(``wtfg.tasks.search.config.CONSISTENT_ESTIMATION``): the same recorded trajectories, fresh sensor noise on
their true readings in every replicate, the targets judged from their first sighting.
"""

from __future__ import annotations

import pytest
import torch

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    from wtfg.tasks.search.consistency import record_runs

    torch.set_num_threads(1)
    # seeds 400-411: disjoint from the runs the consistent configuration was tuned on (100-105, 300-323)
    return record_runs(tmp_path_factory.mktemp("search_consistency"), episodes=12, seed=400)


def _rows(logs, options, dropout=0.0):
    from wtfg.tasks.search.consistency import search_consistency

    return {r["group"]: r for r in search_consistency(logs, dropouts=(dropout,), by="group", discovered_only=True,
                                                      replicates=4, seed=2, graph_options=options)}


def test_every_group_is_consistent_in_the_consistent_configuration_and_not_without_it(logs):
    from wtfg.tasks.search.config import CONSISTENT_ESTIMATION

    consistent = _rows(logs, CONSISTENT_ESTIMATION)
    for group, row in consistent.items():
        assert row["nees_mc_runs"] == 48
        assert row["nees_mc_inside"], (group, row["nees_mc_mean"], row["nees_mc_low"], row["nees_mc_high"])
    # not the ground-frame targets' NIS: the LiDAR fixes' bias model breaks at a change of ray (results/README.md)
    for group in ("drone", "ground", "target"):
        assert consistent[group]["nis_inside"], (group, consistent[group]["nis_mean"])
    # the graph as the policies run it: the fictitious process noise leaves the robots conservative
    default = _rows(logs, None)
    for group in ("drone", "ground"):
        assert default[group]["nees_mc_mean"] < default[group]["nees_mc_low"], default[group]
    # the measured process noise without the consider fold: the ground-frame targets take the same world
    # estimate again at every step and grow overconfident
    folded = _rows(logs, {**CONSISTENT_ESTIMATION, "cross_covariances": False})
    assert folded["target, ground frame"]["nees_mc_mean"] > 5.0


def test_half_the_readings_dropped_leave_the_re_used_estimates_consistent(logs):
    from wtfg.tasks.search.config import CONSISTENT_ESTIMATION

    rows = _rows(logs, CONSISTENT_ESTIMATION, dropout=0.5)
    for group in ("target", "target, ground frame"):
        assert rows[group]["nees_mc_inside"], (group, rows[group]["nees_mc_mean"])
