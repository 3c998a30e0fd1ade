"""The compiled kernels (numba): their data layouts (:mod:`~service.core.kernels.layout`), the kinematics
(:mod:`~service.core.kernels.kinematics`), one policy step (:mod:`~service.core.kernels.loop`), the goals below a
pose (:mod:`~service.core.kernels.goals`) and the polish (:mod:`~service.core.kernels.polish`). Their numpy
reference is :mod:`service.core.formulation` and :mod:`service.core.kinematics`, number for number."""
