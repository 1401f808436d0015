"""Shared fixtures: the repository's config files, loaded once per session; what the OS grants."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from controller.config import LoadedRobot, ServiceConfig, load_robot_config, load_service_config

CONFIG = Path(__file__).resolve().parents[1] / "config"
ROBOTS = ("piper", "realman", "aloha")


@pytest.fixture(scope="session")
def config_dir() -> Path:
    return CONFIG


@pytest.fixture(scope="session")
def robots() -> dict[str, LoadedRobot]:
    return {name: load_robot_config(CONFIG / "robots" / f"{name}.yaml") for name in ROBOTS}


@pytest.fixture(scope="session")
def service() -> ServiceConfig:
    return load_service_config(CONFIG / "service.yaml")[0]


@pytest.fixture(scope="session")
def fifo_granted() -> bool:
    """Whether a process of this test run may have SCHED_FIFO priority 50 (tried in a child, so
    this process's own scheduling is left alone). The real-time tests assert what the service
    does in either case."""
    probe = "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))"
    return subprocess.run([sys.executable, "-c", probe], capture_output=True).returncode == 0
