"""Material parameters of the deformable object."""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import ConfigError


@dataclass(frozen=True)
class Material:
    """young [Pa], poisson [-] in (-1, 0.5), density [kg/m^3]."""

    young: float
    poisson: float
    density: float = 1000.0

    def __post_init__(self) -> None:
        if not self.young > 0:
            raise ConfigError(f"Young's modulus must be > 0 Pa, got {self.young}")
        if not -1.0 < self.poisson < 0.5:
            raise ConfigError(f"Poisson ratio must lie in (-1, 0.5), got {self.poisson}")
        if not self.density > 0:
            raise ConfigError(f"density must be > 0 kg/m^3, got {self.density}")

    def lame(self) -> tuple[float, float]:
        """(mu, lambda) Lame parameters [Pa]."""
        E, nu = self.young, self.poisson
        mu = E / (2 * (1 + nu))
        lam = E * nu / ((1 + nu) * (1 - 2 * nu))
        return mu, lam
