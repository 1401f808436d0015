"""Allowed contacts (``safety.allowed_contacts``): capsule pairs whose contact is the work.

ALOHA's Transfer Cube hands the cube from one gripper to the other: the two gripper capsules
overlap at the hand-over, so a monitor that checks that pair halts the task there. The pair is
allowed in ``config/robots/aloha.yaml``; every other pair must keep its check.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from controller.config import load_robot_config
from drivers import ConfigError, ModelError
from safety.geometry import ProximityConfig, ProximityMonitor, ScaleReason
from sim.aloha_tasks import make_task
from sim.scripted_experts import EXPERTS, make_rig, run_episode

ROOT = Path(__file__).resolve().parents[1]
GRIPPERS = ("vx300s_left/gripper_link", "vx300s_right/gripper_link")


@pytest.fixture(scope="module")
def handover(robots) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The scripted expert's two configurations (arm -> q [rad]) around the tick at which its
    grippers come closest: the step into the hand-over."""
    aloha = robots["aloha"]
    task = make_task("transfer_cube")
    sim, arms = make_rig(task, aloha.description, aloha.arm_specs)
    episode = run_episode(task, EXPERTS["transfer_cube"](), sim, arms, np.random.RandomState(3))
    assert episode.success
    mon = ProximityMonitor(aloha.description, home_rad=np.array(aloha.config.home_rad))
    k_pair = [k for k in range(len(mon.model.pairs)) if set(mon.model.pair_names(k)) == set(GRIPPERS)]
    assert len(k_pair) == 1
    q = [{"left": row[:6], "right": row[7:13]} for row in episode.qpos]
    gaps = [mon.distances(c).pair_clearance_m[k_pair[0]] for c in q]
    k = int(np.argmin(gaps))
    assert gaps[k] < 0.0 and gaps[k - 5] > gaps[k]  # the capsules do overlap, approached from further away
    return q[k - 5], q[k]


def test_the_hand_over_halts_unless_the_gripper_pair_is_allowed(robots, handover):
    aloha = robots["aloha"]
    home = np.array(aloha.config.home_rad)
    q_before, q_at = handover
    checked = ProximityMonitor(aloha.description, home_rad=home)
    decisions = checked.speed_scale(q_before, q_at)
    assert all(d.halt and d.reason is ScaleReason.HALT_FOR_COLLISION for d in decisions.values())
    assert any("gripper_link - vx300s_right/gripper_link" in d.detail for d in decisions.values())

    allowed = aloha.config.safety.allowed_contacts
    assert set(map(frozenset, allowed)) == {frozenset(GRIPPERS), frozenset((GRIPPERS[0], "table")),
                                            frozenset((GRIPPERS[1], "table"))}  # fmt: skip
    mon = ProximityMonitor(aloha.description, ProximityConfig(allowed_contacts=allowed), home_rad=home)
    names = {frozenset(mon.model.pair_names(k)) for k in range(len(mon.model.pairs))}
    assert frozenset(GRIPPERS) not in names and len(mon.model.allowed_pairs) == 3
    assert len(mon.model.pairs) == len(checked.model.pairs) - 3  # nothing else was dropped
    # The wrists and forearms are still checked against the other arm's gripper and the table.
    assert {frozenset(("vx300s_left/wrist_link", GRIPPERS[1])), frozenset(("vx300s_right/wrist_link", "table")),
            frozenset(("vx300s_left/lower_forearm_link", GRIPPERS[1]))} <= names  # fmt: skip
    for d in mon.speed_scale(q_before, q_at).values():
        assert "gripper_link - vx300s_right/gripper_link" not in d.detail


def test_an_unknown_capsule_is_a_config_error_naming_the_file_and_key(tmp_path, robots):
    with pytest.raises(ModelError, match=r"allowed_contacts\[0\]\[0\]: no capsule 'gripper'.*vx300s_left/gripper_link"):
        ProximityMonitor(robots["aloha"].description, ProximityConfig(allowed_contacts=(("gripper", "table"),)))
    text = (ROOT / "config" / "robots" / "aloha.yaml").read_text()
    assert "    - [vx300s_right/gripper_link, table]\n" in text
    bad = tmp_path / "aloha.yaml"
    bad.write_text(text.replace("    - [vx300s_right/gripper_link, table]\n", "    - [vx300s_right/gripper, table]\n"))
    line = next(i for i, s in enumerate(bad.read_text().splitlines(), 1) if "vx300s_right/gripper, table" in s)
    with pytest.raises(ConfigError, match=rf"aloha.yaml:{line}.*safety.allowed_contacts\[2\]\[0\]: no capsule "
                                          r"'vx300s_right/gripper'"):  # fmt: skip
        load_robot_config(bad)
    bad.write_text(text.replace("    - [vx300s_right/gripper_link, table]\n", "    - [table, table]\n"))
    with pytest.raises(ConfigError, match=r"safety.allowed_contacts\[2\]: 'table' paired with itself"):
        load_robot_config(bad)
