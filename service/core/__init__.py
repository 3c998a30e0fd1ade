"""The instrument and its model, pure: kinematics, the formulation, the compiled kernels (``kernels/``)."""

from service.core import kernel_cache

kernel_cache.configure()  # before any kernel is compiled or loaded: one cache folder per version of the sources
