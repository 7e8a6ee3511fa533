"""Take-off and landing as the Bebop confirms them, sans-IO (no sockets, threads or clocks).

The Bebop acknowledges TakeOff and Landing at the ARNetworkAL level whether or not it flies them (a
critical battery, an alert): only FlyingStateChanged says what it does. A `FlightAction` follows one:

    running  sent, waiting for the drone to report it under way (takeoff: motor_ramping, takingoff or
             usertakeoff; land: landing) or done; not seen within `timeout`: failed, "still reports ..."
    running  under way, until the drone reports it done (takeoff: hovering or flying; land: landed);
             a state that contradicts it (a take-off that ends landed, a landing that ends hovering)
             fails it
    done / failed / cancelled (a newer action replaced it)

Emergency (motors cut) fails either at any time. `as_dict()` is what the link's health detail shows
under "action", as the MAVLink link shows its operator sequences.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class _Rule:
    command: str  # the ARCommand sent, for messages
    progress: str  # what the drone is doing once under way
    under_way: frozenset[str]
    done: frozenset[str]


RULES = {
    "takeoff": _Rule("TakeOff", "taking off", frozenset({"motor_ramping", "takingoff", "usertakeoff"}),
                     frozenset({"hovering", "flying"})),
    "land": _Rule("Landing", "landing", frozenset({"landing"}), frozenset({"landed"})),
}
ALWAYS_FAILS = frozenset({"emergency", "emergency_landing"})


class FlightAction:
    def __init__(self, action: str, flying_state: str | None, now: float, timeout: float):
        self.action = action
        self.state = "running"
        self._rule = RULES[action]
        self._flying_state = flying_state or "no flying state"
        self._sent = now
        self._timeout = timeout
        self._under_way = False
        self.message = f"{action}: {self._rule.command} sent, waiting for the Bebop to report {self._rule.progress}"

    @property
    def running(self) -> bool:
        return self.state == "running"

    def on_flying_state(self, flying_state: str) -> None:
        self._flying_state = flying_state
        if not self.running:
            return
        rule = self._rule
        if flying_state in rule.done:
            self.state, self.message = "done", f"{self.action}: done, {flying_state}"
        elif flying_state in rule.under_way:
            self._under_way = True
            self.message = f"{self.action}: {rule.progress}"
        elif flying_state in ALWAYS_FAILS or self._under_way:
            self.state = "failed"
            self.message = f"{self.action} failed: the Bebop reports {flying_state} instead of {rule.progress}"

    def poll(self, now: float) -> None:
        """Fail a command the drone has shown no sign of flying within the timeout."""
        if self.running and not self._under_way and now - self._sent > self._timeout:
            self.state = "failed"
            self.message = (f"{self.action} failed: the Bebop still reports {self._flying_state} "
                            f"{self._timeout:g} s after {self._rule.command}")

    def on_send_failed(self, tries: int) -> None:
        if self.running:
            self.state = "failed"
            self.message = f"{self.action} failed: {self._rule.command} not acknowledged after {tries} tries"

    def cancel(self, why: str) -> None:
        if self.running:
            self.state, self.message = "cancelled", f"{self.action} cancelled: {why}"

    def as_dict(self) -> dict:
        return {"state": self.state, "message": self.message}
