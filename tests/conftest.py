import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=1")

import jax

# References are compared in float64 throughout the suite.
jax.config.update("jax_enable_x64", True)
