"""Shared test helpers (importable: tests/ is on pytest's pythonpath)."""
import numpy as np


def unit(az_deg):
    """Unit vector(s) of azimuth(s) in deg in the tile frame: (sin a, -cos a)."""
    a = np.deg2rad(np.asarray(az_deg, dtype=float))
    return np.stack([np.sin(a), -np.cos(a)], axis=-1)


def consistent_slices(cam, psi, n, dist):
    """Scene points exactly on the slice rays: p_k = cam + d_k * u(psi + 360 k/n)."""
    u = unit(psi + 360.0 * np.arange(n) / n)
    return np.asarray(cam, float) + np.asarray(dist, float)[:, None] * u


