"""Wave-propagation priors: how long a disturbance at a joint takes to travel along the links to the tip.

The seed's equations are dimensionally off. Its torsional speed (eq. 10) uses Young's modulus, sqrt(E/ρ),
which is the longitudinal bar speed; torsional waves travel at sqrt(G/ρ). Its bending "velocity" (eq. 11),
sqrt(EI/(ρA)), has units of m²/s, not m/s: bending waves in an Euler–Bernoulli beam are dispersive, with
phase speed c_p = sqrt(ω)·(EI/(ρA))^(1/4) and group speed c_g = 2·c_p, so a bending delay only means
something at a stated frequency. Here each prior is the group delay L / c_g at the dominant frequency of the
joint's command, summed over the links between the joint and the tip.

And a caveat the numbers make plain: at the circle's 0.2 Hz a bending wavelength is tens of metres, far
longer than a 0.44 m link, so the link moves quasi-statically (its first mode is near 8 Hz) and no wave
"delay" of that size can appear in the data. The lag the seed saw is the servo's (≈ 1/Kv). The prior is
reported beside the measurement, and bounds the search window from below only where it is physically
meaningful (the link at least a quarter wavelength long).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.params import LinkParams

SEED_PRIORS_S = {"joint1": 0.000175, "joint2": 0.109, "joint3": 0.073}
# links between each joint of the 2-link, 3-DOF arm and its tip
ARM_PATHS = {"joint1": (0, 1), "joint2": (0, 1), "joint3": (1,)}


def torsional_speed_m_s(link: LinkParams) -> float:
    return math.sqrt(link.shear_modulus_pa / link.density_kg_m3)


def bending_phase_speed_m_s(link: LinkParams, frequency_hz: float) -> float:
    area = math.pi * link.radius_m**2
    second_moment = math.pi * link.radius_m**4 / 4
    omega = 2 * math.pi * frequency_hz
    return math.sqrt(omega) * (link.youngs_modulus_pa * second_moment / (link.density_kg_m3 * area)) ** 0.25


def dominant_frequency_hz(signals: list[np.ndarray], fps: float) -> float:
    """Frequency of the largest peak (above DC) of the mean periodogram of detrended signals."""
    from scipy import signal as sps

    spectra, freqs = [], None
    n = min(len(s) for s in signals)
    for s in signals:
        f, p = sps.periodogram(sps.detrend(np.asarray(s, dtype=float)[:n]), fs=fps, window="hann")
        spectra.append(p)
        freqs = f
    mean = np.mean(spectra, axis=0)
    mean[0] = 0.0
    return float(freqs[int(np.argmax(mean))])


@dataclass
class Prior:
    joint: str
    frequency_hz: float
    prior_s: float
    torsional_s: float
    links: list[dict]
    quasi_static: bool
    seed_s: float | None

    def to_json(self) -> dict:
        return {
            "prior_s": round(self.prior_s, 6),
            "model": "bending group delay L / (2·sqrt(ω)·(EI/ρA)^¼), summed over the links to the tip",
            "dominant_frequency_hz": round(self.frequency_hz, 4),
            "torsional_s": round(self.torsional_s, 7),
            "links": self.links,
            "quasi_static": self.quasi_static,
            "seed_prior_s": self.seed_s,
        }


def prior(joint: str, path: tuple[int, ...], links: list[LinkParams], frequency_hz: float) -> Prior:
    frequency_hz = max(frequency_hz, 1e-3)
    total, torsional, rows, quasi_static = 0.0, 0.0, [], True
    for index in path:
        link = links[index]
        phase = bending_phase_speed_m_s(link, frequency_hz)
        group = 2 * phase
        wavelength = phase / frequency_hz
        quasi_static &= link.length_m < wavelength / 4
        total += link.length_m / group
        torsional += link.length_m / torsional_speed_m_s(link)
        rows.append(
            {
                "link": link.name,
                "bending_phase_speed_m_s": round(phase, 4),
                "bending_group_speed_m_s": round(group, 4),
                "wavelength_m": round(wavelength, 3),
                "torsional_speed_m_s": round(torsional_speed_m_s(link), 1),
                "seed_eq11_sqrt_EI_over_rhoA_m2_s": round(
                    math.sqrt(
                        link.youngs_modulus_pa
                        * math.pi
                        * link.radius_m**4
                        / 4
                        / (link.density_kg_m3 * math.pi * link.radius_m**2)
                    ),
                    4,
                ),
            }
        )
    return Prior(joint, frequency_hz, total, torsional, rows, quasi_static, SEED_PRIORS_S.get(joint))


# what align.json says about the seed's equations and, where the links move quasi-statically, the priors
SEED_EQUATION_NOTES = (
    "seed eq. 10 uses E for torsional waves: the torsional speed is sqrt(G/ρ) (sqrt(E/ρ) is the bar speed)",
    "seed eq. 11, sqrt(EI/(ρA)), has units m²/s: bending waves are dispersive, c_p = sqrt(ω)(EI/ρA)^¼, "
    "c_g = 2 c_p; priors here are group delays at each joint's dominant command frequency",
)
QUASI_STATIC_NOTE = (
    "at these frequencies a bending wavelength is far longer than the links: they move quasi-statically, so "
    "the wave prior is not a delay the data can show; the measured lag is the servo's"
)
