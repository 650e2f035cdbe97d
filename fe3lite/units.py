"""Unit conversions: the one place where degrees, feet and kJ meet the SI used inside."""

FT = 0.3048                    # m per foot
J_PER_KJ = 1000.0

NMAC_RADIUS_M = 500 * FT       # 152.4 m, FAA NMAC horizontal
NMAC_HEIGHT_M = 100 * FT       # 30.48 m, FAA NMAC vertical
CRUISE_ALT_M = 400 * FT        # 121.92 m


def heading_deg(hx, hy):
    """Heading (deg, clockwise from north, in [0, 360)) of a unit vector (east, north).

    Works on floats, NumPy arrays and torch tensors.
    """
    try:
        import torch

        if isinstance(hx, torch.Tensor):
            return torch.remainder(torch.rad2deg(torch.atan2(hx, hy)), 360.0)
    except ImportError:  # pragma: no cover
        pass
    import numpy as np

    return np.remainder(np.degrees(np.arctan2(hx, hy)), 360.0)
