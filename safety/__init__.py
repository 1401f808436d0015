"""The safety monitor: the last gate between the controller and every driver."""

from .config import EngageConfig, SafetyConfig, WorkspaceConfig
from .events import Fault, FaultBook, ResetRefused, SafetyEvent, SafetyEventKind, StopCategory
from .monitor import ArmSafety, EngagementRefused, ImplausibleFeedback, SafetyMonitor, SafetyStatus, ScaleProvider

__all__ = [
    "ArmSafety",
    "EngageConfig",
    "EngagementRefused",
    "Fault",
    "FaultBook",
    "ImplausibleFeedback",
    "ResetRefused",
    "SafetyConfig",
    "SafetyEvent",
    "SafetyEventKind",
    "SafetyMonitor",
    "SafetyStatus",
    "ScaleProvider",
    "StopCategory",
    "WorkspaceConfig",
]
