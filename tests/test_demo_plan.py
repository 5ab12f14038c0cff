"""The demo's plan: what each stage is asked to do, without running it."""

from pathlib import Path

import pytest

from metricnet_data.demo import PROFILES, plan


def _eval_args(stages) -> list[list[str]]:
    return [[str(a) for a in s.args] for s in stages if s.args[:2] == ["eval", "sim"]]


def _opt(args: list[str], name: str) -> str:
    return args[args.index(name) + 1]


@pytest.mark.parametrize("profile", ["default", "small", "full"])
def test_lockstep_groups_follow_the_profile_not_the_workers(profile):
    """Every eval stage runs lockstep groups of the profile's size, whatever --workers is (so the demo's results do
    not depend on it), and the default's 48 benchmark units make two whole groups, one per default worker."""
    by_workers = {w: _eval_args(plan(Path("out"), w, profile=profile)) for w in (1, 2, 5)}
    sizes = {w: [_opt(a, "--batch-runs") for a in args] for w, args in by_workers.items()}
    assert len(by_workers[2]) == 3
    assert sizes[1] == sizes[2] == sizes[5]
    p = PROFILES[profile]
    assert set(sizes[2]) == {str(p["batch_runs"])}
    for args in by_workers[2]:
        units = p["bench_trajectories"] * int(_opt(args, "--seeds"))
        if profile != "small":
            assert units % p["batch_runs"] == 0 and units // p["batch_runs"] == 2
