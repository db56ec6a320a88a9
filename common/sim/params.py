"""DisasterSim's system parameters, with the defaults of section 5.2 of the paper.

Every field can be set by a scene file's ``params`` object and by a keyword argument of the env
(the keyword wins). Names carry their unit.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, fields
from typing import Any

from disastervc.common.config.loader import build_dataclass

SPEED_OF_LIGHT_MPS = 299_792_458.0
MAX_MOVES = 20_000
"""Largest move table (n_polar x n_azimuth x n_distance) a scene may ask for."""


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
    """|P_t^u|: at most how many nearest PoIs still holding data, within ``service_radius_m``, a UV
    serves per slot, round robin."""
    service_radius_m: float | None = None
    """Only PoIs within this 3D distance of a UV (metres) are in its serviced set P_t^u. None (the
    default) is the LoS range at snr0: the distance at which a PoI straight below the UV (elevation 90
    degrees) has snr == snr0_db (:func:`los_range_at_snr0_m`, 55.3 m with the paper's channel), so it
    follows snr0_db and every channel parameter. A PoI outside the radius is neither collected nor
    dropped. Any radius at least the workzone's diagonal gives the first reading of the serviced set
    (the n_serviced nearest PoIs wherever they are, e.g. ``service_radius_m=1e4``)."""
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
    that runs out of energy (once). Default 0, measured under the first reading of the serviced set
    (every UV servicing PoIs out of range, so dropping most of what it moved): since dropped data stays
    at the PoI, the collection term earns only 0.001-0.1 a slot (it is multiplied by 1 - drop share, near 0.1 while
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
        divisions = self.n_polar * self.n_azimuth * self.n_distance
        if divisions > MAX_MOVES:
            raise ValueError(f"params.n_polar x n_azimuth x n_distance = {self.n_polar} x {self.n_azimuth} x "
                             f"{self.n_distance} = {divisions:,} moves per UV; at most {MAX_MOVES:,} (the policy "
                             "scores every one; the default 5 x 8 x 5 is 200)")
        for name in ("n_polar", "n_distance"):
            if getattr(self, name) < 2:
                raise ValueError(f"params.{name} must be at least 2 (linspace end points), "
                                 f"got {getattr(self, name)}")
        radius = self.service_radius_m
        if radius is not None and (isinstance(radius, bool) or not isinstance(radius, int | float)
                                   or not math.isfinite(radius) or radius < 0):
            raise ValueError(f"params.service_radius_m must be a finite number of metres >= 0 or null "
                             f"(the LoS range at snr0), got {radius!r}")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "service_radius_m":
                continue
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

    @functools.cached_property
    def resolved_service_radius_m(self) -> float:
        """The serviced-set radius in force: ``service_radius_m``, or the LoS range at snr0 if None.
        Cached: every env step asks (the params are frozen, so it cannot go stale)."""
        return los_range_at_snr0_m(self) if self.service_radius_m is None else float(self.service_radius_m)

    def resolved_dict(self) -> dict[str, Any]:
        """:meth:`to_dict` with ``service_radius_m`` replaced by the radius in force: what a run prints and
        stores as its settings (loading it back gives the same physics)."""
        return {**self.to_dict(), "service_radius_m": self.resolved_service_radius_m}

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    def replace(self, **overrides: Any) -> SimParams:
        """A copy with ``overrides`` applied; an unknown name is an error that lists the known ones."""
        check_param_names(overrides, where="params")
        return build_dataclass(SimParams, {**self.to_dict(), **overrides}, where="params")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def los_range_at_snr0_m(params: SimParams) -> float:
    """The distance l at which a PoI straight below a UV (elevation 90 degrees) reaches snr0 (eqs 2-3):
    snr0 = Psi_tx - 20 log10(4 pi f l / c) - L90 - Psi_n with L90 = psi_nlos + (psi_los - psi_nlos) /
    (1 + alpha1 exp(-alpha2 90)), so l = c / (4 pi f) 10^((Psi_tx - Psi_n - snr0 - L90) / 20).
    55.3 m with the paper's values (snr0 = 15 dB); 69.6 m at 13 dB, 43.9 m at 17 dB."""
    excess_90_db = params.psi_nlos_db + (params.psi_los_db - params.psi_nlos_db) / (
        1.0 + params.alpha1 * math.exp(-params.alpha2 * 90.0))
    margin_db = params.ptx_dbm - params.noise_dbm - params.snr0_db - excess_90_db
    return SPEED_OF_LIGHT_MPS / (4.0 * math.pi * params.freq_hz) * 10.0 ** (margin_db / 20.0)


def check_param_names(values: dict[str, Any], where: str) -> None:
    unknown = sorted(set(values) - set(SimParams.field_names()))
    if unknown:
        raise ValueError(f"{where}: unknown parameter {', '.join(map(repr, unknown))}; "
                         f"known: {', '.join(SimParams.field_names())}")
