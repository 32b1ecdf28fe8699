"""The radiograph simulator: X-ray-like images of a CT, with what a radiograph has and a DRR lacks.

:func:`simulate_xray` (exported as ``warpdrr.simulate_xray``) splits each voxel's CT number into
materials (:mod:`~warpdrr.simulate.materials`), integrates each along the rays in the Warp ray march,
and forms the polychromatic image with energy-dependent attenuation, tube spectra and the heel effect
from shipped tables (:mod:`~warpdrr.simulate.tables`, made by ``scripts/make_xray_tables.py`` from
spekpy and xraydb), then scatter, quantum noise, detector blur, collimation, tone curve and inversion.
:data:`REALISM_LEVELS` names three settings; :func:`sample_realism` draws randomised ones for training.
"""

from . import realism, xray
from .materials import CHANNELS, density_from_hu, material_channels
from .realism import REALISM_LEVELS, REALISM_RANGES, sample_realism
from .xray import (
    DEFAULT_AL_MM,
    DEFAULT_KVP,
    HEEL_SIDES,
    collimation_mask,
    expose,
    invert_image,
    project_materials,
    simulate_xray,
)

__all__ = [*xray.__all__, *realism.__all__, "CHANNELS", "density_from_hu", "material_channels"]
