"""The settings types the front ends fill in (re-exported so that ``ui`` and ``cli`` need
nothing from ``core`` directly)."""
from __future__ import annotations

from ..core.registration.completion import CompletionSettings
from ..core.registration.pipeline import RegistrationSettings
from ..core.registration.sns import SNSSettings

__all__ = ["CompletionSettings", "RegistrationSettings", "SNSSettings"]
