"""Mixed releases: this release's robot side with the previous release's compute side (and its
client), and the reverse, each process its own release's code, through a real router
(devtools/skew_test.py, ``make skew-test``). A search, a training run and a stabilized trial go
through both ways and the trial holds."""

from __future__ import annotations

import pytest

from devtools import skew_test
from grasp_stabilizer.shared.contracts.release import RELEASE


@pytest.fixture(scope="module")
def previous(tmp_path_factory):
    try:
        return skew_test.unpack(skew_test.PREVIOUS, tmp_path_factory.mktemp("skew"))
    except skew_test.Unavailable as err:
        pytest.skip(str(err))  # a clone without the history (shallow, or an archive)


def test_the_previous_release_is_another_release_with_the_same_contract_names(previous):
    tree = previous.parent / "tree"
    assert (tree / "shared" / "contracts" / "msgs.py").exists()
    assert not (tree / "shared" / "contracts" / "release.py").exists()  # 0.1.0 knew no versions
    assert skew_test.PREVIOUS.number != RELEASE


@pytest.mark.parametrize("robot_is_previous", [False, True], ids=["robot-this_compute-previous", "robot-previous_compute-this"])
def test_a_trial_holds_with_the_releases_mixed(previous, tmp_path, robot_is_previous):
    robot, compute = (previous, None) if robot_is_previous else (None, previous)
    res = skew_test.run_direction(robot, compute, tmp_path, "skew", search_steps=150, trial_steps=60)
    assert res["problems"] == [], f"{res['problems']} (logs in {res['logs']})"
    seen, code = res["seen"], res["code"]
    # each side ran the code it was meant to, and the client was the compute side's
    assert code["robot" if robot_is_previous else "compute"].startswith(str(previous.parent))
    assert not code["compute" if robot_is_previous else "robot"].startswith(str(previous.parent))
    assert seen["release"] == (RELEASE if robot_is_previous else skew_test.PREVIOUS.number)
    assert seen["steps"] == 60 and seen["released_at_s"] is None and seen["u_within_limits"]
    assert not any(k.startswith(("dropped:", "ignored_field:")) for k in seen["hand_io_counters"])


def test_a_relative_work_folder_is_unpacked_where_other_processes_find_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    try:
        pkg = skew_test.unpack(skew_test.PREVIOUS, tmp_path.relative_to(tmp_path) / "runs" / "skew")
    except skew_test.Unavailable as err:
        pytest.skip(str(err))
    assert pkg.is_absolute()
    assert skew_test.code_of(skew_test.release_env(pkg)).startswith(str(pkg.parent))


def test_an_unpack_whose_links_do_not_resolve_is_made_again(tmp_path):
    top = tmp_path / f"release-{skew_test.PREVIOUS.number}"
    (top / "pkg" / "grasp_stabilizer").mkdir(parents=True)
    (top / "pkg" / "grasp_stabilizer" / "shared").symlink_to("nowhere/shared")  # as the relative harness left it
    (top / ".complete").write_text("v0.1.0\n")
    try:
        pkg = skew_test.unpack(skew_test.PREVIOUS, tmp_path)
    except skew_test.Unavailable as err:
        pytest.skip(str(err))
    assert all((pkg / "grasp_stabilizer" / r).resolve().is_dir() for r in skew_test.ROOMS)
