"""The ARCommands this project sends or reads, with ids and argument layouts from Parrot's arsdk-xml
(common.xml, ardrone3.xml). tests/test_bebop_codec.py checks every entry against the XML files that
pyparrot ships, so a typo here fails a test rather than a flight.

`buffer` is the XML's buffer attribute (ACK when absent): NON_ACK goes on a fire-and-forget buffer,
ACK on an acknowledged one, HIGH_PRIO on the emergency buffer. `retry_forever` is the XML's
timeout="RETRY": resend until acknowledged instead of giving up after a few tries.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True, slots=True)
class CommandSpec:
    name: str  # project.Class.Command, as in the XML
    project: int
    klass: int
    cmd: int
    args: tuple[tuple[str, str], ...] = ()  # (name, type) in wire order
    buffer: str = "ACK"
    retry_forever: bool = False
    enums: dict[str, tuple[str, ...]] = field(default_factory=dict)  # enum argument -> names by value

    @property
    def ids(self) -> tuple[int, int, int]:
        return (self.project, self.klass, self.cmd)


FLYING_STATES = ("landed", "takingoff", "hovering", "flying", "landing", "emergency", "usertakeoff",
                 "motor_ramping", "emergency_landing")

# ardrone3.PilotingState.AlertStateChanged, by value.
ALERT_STATES = ("none", "user", "cut_out", "critical_battery", "low_battery", "too_much_angle")

_F3 = (("current", "float"), ("min", "float"), ("max", "float"))

COMMANDS: tuple[CommandSpec, ...] = (
    CommandSpec("common.Settings.AllSettings", 0, 2, 0, retry_forever=True),
    CommandSpec("common.SettingsState.AllSettingsChanged", 0, 3, 0, retry_forever=True),
    CommandSpec("common.Common.AllStates", 0, 4, 0, retry_forever=True),
    CommandSpec("common.CommonState.AllStatesChanged", 0, 5, 0, retry_forever=True),
    CommandSpec("common.CommonState.BatteryStateChanged", 0, 5, 1, (("battery_percent", "u8"),), buffer="NON_ACK"),
    CommandSpec("ardrone3.Piloting.TakeOff", 1, 0, 1),
    CommandSpec(
        "ardrone3.Piloting.PCMD", 1, 0, 2,
        (("flag", "u8"), ("roll", "i8"), ("pitch", "i8"), ("yaw", "i8"), ("gaz", "i8"), ("timestampAndSeqNum", "u32")),
        buffer="NON_ACK",
    ),
    CommandSpec("ardrone3.Piloting.Landing", 1, 0, 3),
    CommandSpec("ardrone3.Piloting.Emergency", 1, 0, 4, buffer="HIGH_PRIO", retry_forever=True),
    CommandSpec("ardrone3.PilotingState.FlyingStateChanged", 1, 4, 1, (("state", "enum"),),
                enums={"state": FLYING_STATES}),
    CommandSpec("ardrone3.PilotingState.AlertStateChanged", 1, 4, 2, (("state", "enum"),),
                enums={"state": ALERT_STATES}),
    CommandSpec("ardrone3.PilotingState.SpeedChanged", 1, 4, 5,
                (("speedX", "float"), ("speedY", "float"), ("speedZ", "float")), buffer="NON_ACK"),
    CommandSpec("ardrone3.PilotingState.AttitudeChanged", 1, 4, 6,
                (("roll", "float"), ("pitch", "float"), ("yaw", "float")), buffer="NON_ACK"),
    CommandSpec("ardrone3.PilotingState.AltitudeChanged", 1, 4, 8, (("altitude", "double"),), buffer="NON_ACK"),
    CommandSpec("ardrone3.PilotingSettings.MaxTilt", 1, 2, 1, (("current", "float"),)),
    CommandSpec("ardrone3.PilotingSettingsState.MaxTiltChanged", 1, 6, 1, _F3),
    CommandSpec("ardrone3.SpeedSettings.MaxVerticalSpeed", 1, 11, 0, (("current", "float"),)),
    CommandSpec("ardrone3.SpeedSettings.MaxRotationSpeed", 1, 11, 1, (("current", "float"),)),
    CommandSpec("ardrone3.SpeedSettingsState.MaxVerticalSpeedChanged", 1, 12, 0, _F3),
    CommandSpec("ardrone3.SpeedSettingsState.MaxRotationSpeedChanged", 1, 12, 1, _F3),
    CommandSpec("ardrone3.MediaStreaming.VideoEnable", 1, 21, 0, (("enable", "u8"),)),
    CommandSpec("ardrone3.MediaStreamingState.VideoEnableChanged", 1, 22, 0, (("enabled", "enum"),),
                enums={"enabled": ("enabled", "disabled", "error")}),
)

BY_NAME = {spec.name: spec for spec in COMMANDS}
BY_IDS = {spec.ids: spec for spec in COMMANDS}
