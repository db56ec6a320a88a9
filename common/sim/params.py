"""DisasterSim's system parameters, with the defaults of section 5.2 of the paper.

Every field can be set by a scene file's ``params`` object and by a keyword argument of the env
(the keyword wins). Names carry their unit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any

SPEED_OF_LIGHT_MPS = 299_792_458.0


@dataclass(frozen=True)
class SimParams:
    """Physical and task parameters of one DisasterSim episode.

    Defaults are section 5.2's. The three action divisions, ``l_max_m`` and ``penalty`` are ours:
    the paper only says each action component is "discretised into equal divisions".
    """

    T: int = 400
    """Number of timeslots in an episode."""
    tau_s: float = 20.0
    """Length of one timeslot, seconds (movement then collection)."""
    speed_mps: float = 20.0
    """UV movement speed mu, m/s; moving l metres takes l / speed seconds of the slot."""
    e0_kj: float = 1500.0
    """Initial energy of every UV, kJ."""
    beta1_kj_per_m: float = 0.075
    """Energy per metre flown, kJ/m (section 3.1.3)."""
    beta2_kj_per_s: float = 0.025
    """Energy per second of data collection, kJ/s (section 3.1.3)."""
    freq_hz: float = 2.4e9
    """Channel frequency f of eq 2, Hz."""
    bandwidth_hz: float = 20e6
    """Bandwidth W of the rate formula, Hz."""
    ptx_dbm: float = 20.0
    """PoI transmit power Psi_tx, dBm."""
    noise_dbm: float = -70.0
    """Average noise power Psi_n, dBm."""
    psi_los_db: float = 0.1
    """Excess loss on a line-of-sight link, dB (eq 2)."""
    psi_nlos_db: float = 21.0
    """Excess loss on a non-line-of-sight link, dB (eq 2)."""
    alpha1: float = 39.79
    """Environment constant alpha_1 of eq 2 (urban)."""
    alpha2: float = 0.43
    """Environment constant alpha_2 of eq 2, per degree of elevation."""
    snr0_db: float = 15.0
    """SNR threshold of eq 3: a link below it delivers nothing and its data is dropped."""
    n_serviced: int = 10
    """|P_t^u|: how many nearest PoIs still holding data a UV serves per slot, round robin."""
    l_max_m: float = 100.0
    """Longest move in one slot, m. 100 m takes a quarter of a slot at 20 m/s and is about twice the
    ~55 m range at which a link straight below a UV still reaches snr0 = 15 dB."""
    n_polar: int = 5
    """Divisions of the polar angle over [0, pi] (0 points up): 0, 45, 90, 135, 180 degrees."""
    n_azimuth: int = 8
    """Divisions of the azimuth over [-pi, pi): every 45 degrees, 0 along +x."""
    n_distance: int = 5
    """Divisions of the move length over [0, l_max_m]; index 0 hovers."""
    penalty: float = 0.0
    """rho_t of eq 9 per event: a UV whose move was refused (obstacle or workzone edge), or a UV
    that runs out of energy (once). Default 0, measured: since dropped data stays at the PoI, the
    collection term earns only 0.001-0.1 a slot (it is multiplied by 1 - drop share, near 0.1 while
    most PoIs hold data), and with any penalty from 0.02 up every learner we trained on the tiny scene
    settled on hovering at the start instead of learning to avoid walls. A refused move still costs
    its slot (the UV stays put). Set e.g. ``penalty=1.0`` for the strict form of eq 9."""

    def __post_init__(self) -> None:
        for name in ("T", "n_serviced", "n_polar", "n_azimuth", "n_distance"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"params.{name} must be an integer, got {value!r}")
        for name in ("T", "n_serviced", "n_azimuth"):
            if getattr(self, name) < 1:
                raise ValueError(f"params.{name} must be at least 1, got {getattr(self, name)}")
        for name in ("n_polar", "n_distance"):
            if getattr(self, name) < 2:
                raise ValueError(f"params.{name} must be at least 2 (linspace end points), "
                                 f"got {getattr(self, name)}")
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise ValueError(f"params.{f.name} must be a finite number, got {value!r}")
        positive = ("tau_s", "speed_mps", "e0_kj", "freq_hz", "bandwidth_hz", "l_max_m")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"params.{name} must be positive, got {getattr(self, name)}")
        for name in ("beta1_kj_per_m", "beta2_kj_per_s", "alpha1", "alpha2", "penalty"):
            if getattr(self, name) < 0:
                raise ValueError(f"params.{name} must not be negative, got {getattr(self, name)}")
        if self.l_max_m / self.speed_mps > self.tau_s:
            raise ValueError(
                f"params.l_max_m = {self.l_max_m} m takes {self.l_max_m / self.speed_mps:.1f} s at "
                f"speed_mps = {self.speed_mps}, longer than the slot tau_s = {self.tau_s} s")

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def replace(self, **overrides: Any) -> SimParams:
        """A copy with ``overrides`` applied; an unknown name is an error that lists the known ones."""
        check_param_names(overrides, where="params")
        return dataclasses.replace(self, **_coerce(overrides))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_INT_FIELDS = {"T", "n_serviced", "n_polar", "n_azimuth", "n_distance"}


def _coerce(values: dict[str, Any]) -> dict[str, Any]:
    """JSON has one number type: accept 400.0 for an integer field, and ints for float fields."""
    out: dict[str, Any] = {}
    for name, value in values.items():
        if name in _INT_FIELDS and isinstance(value, float) and value.is_integer():
            value = int(value)
        elif name not in _INT_FIELDS and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        out[name] = value
    return out


def check_param_names(values: dict[str, Any], where: str) -> None:
    unknown = sorted(set(values) - set(SimParams.field_names()))
    if unknown:
        raise ValueError(f"{where}: unknown parameter {', '.join(map(repr, unknown))}; "
                         f"known: {', '.join(SimParams.field_names())}")
