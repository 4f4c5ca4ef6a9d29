"""Settings every test process shares.

JAX's persistent compilation cache (planner.compile_cache, ``$DYNAWARE_JAX_CACHE`` if set) is on
in every test process, as it is in every entry point the tests start (groundstation, sim_link and
the planning worker): a program compiled once by one test, one pytest-xdist worker or one child
process is loaded, not compiled again, by the next. On a fresh machine most of the suite's CPU
time was compilation of the same few programs in many processes.
"""

from planner import compile_cache

compile_cache.enable()
