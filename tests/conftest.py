"""Test-wide strictness and speed settings.

- float32 only (x64 off) so tests see the precision users get;
- rank promotion raises, so silent broadcasting bugs fail loudly;
- JAX's persistent compilation cache under build/, so reruns skip compiles, and XLA's
  optimisation passes off (below);
- four host CPU devices, so sharded sweeps are tested in-process (unsharded code runs on the
  first device as usual).
"""

import os

os.environ.setdefault("JAX_ENABLE_X64", "0")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR",
    os.path.join(os.path.dirname(os.path.dirname(__file__)), "build", "jax_cache"),
)

# The suite compiles hundreds of small programs and runs each briefly, so on a CPU XLA's
# optimisation passes cost more than they save: measured on 2 cores, a cold `make test` takes
# 590 s with them off against 830 s with them on. What the tests check (results against
# independent references, same seed same numbers) holds for either compiler setting; the
# bit-for-bit sweep check (slow) runs its child at the defaults users get.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    ).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", False)
jax.config.update("jax_numpy_rank_promotion", "raise")
# again here in case jax was imported first; the truthy spellings of jax's own env parsing
jax.config.update("jax_disable_most_optimizations",
                  os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"].lower()
                  in ("1", "y", "yes", "t", "true", "on"))
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
