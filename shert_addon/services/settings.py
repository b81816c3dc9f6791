"""The settings types the front ends fill in (re-exported so that ``ui`` and ``cli`` need
nothing from ``core`` directly)."""
from __future__ import annotations

from ..core.completion import CompletionSettings
from ..core.pipeline import RegistrationSettings
from ..core.sns import SNSSettings

__all__ = ["CompletionSettings", "RegistrationSettings", "SNSSettings"]
