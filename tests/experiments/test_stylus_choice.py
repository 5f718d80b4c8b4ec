"""--device console: the browser console's gizmo as the run's stylus, or a clear error without a console."""

from __future__ import annotations

import pytest

from dualtwin.errors import ConfigError
from dualtwin.experiments.demo import CONSOLE_DURATION_S, DemoConfig, natural_duration_s
from dualtwin.experiments.stylus_choice import DEVICE_CHOICES, stylus_device
from dualtwin.haptics.console_stylus import ConsoleStylus
from dualtwin.sides.console_feed import ConsoleChannels
from dualtwin.sides.operator import OperatorConfig


def test_console_is_a_device_choice_with_no_end_of_its_own():
    assert "console" in DEVICE_CHOICES
    factory, natural_s = stylus_device("console", OperatorConfig(), 0.02, console_input_name="dt-input")
    assert natural_s is None
    stylus = factory()
    assert isinstance(stylus, ConsoleStylus) and stylus.config.channel_name == "dt-input"


def test_console_without_a_console_says_to_drop_no_console():
    with pytest.raises(ConfigError, match="--device console needs the console: drop --no-console"):
        stylus_device("console", OperatorConfig(), 0.02)
    with pytest.raises(ConfigError, match="drop --no-console"):
        natural_duration_s(DemoConfig(device="console"))


def test_a_demo_driven_from_the_console_runs_until_stopped_unless_given_a_duration():
    channels = ConsoleChannels(feed_name="dt-feed", input_name="dt-input")
    assert natural_duration_s(DemoConfig(device="console", console=channels)) == CONSOLE_DURATION_S
    assert natural_duration_s(DemoConfig(device="console", console=channels, duration_s=5.0)) == 5.0
