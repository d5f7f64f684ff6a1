# Dask settings for the project's workers (deepforge_ros/parallel.py applies them to its local
# cluster; for `dask worker` on other hosts: DASK_CONFIG=deepforge_ros/config/dask.yaml).
distributed:
  nanny:
    pre-spawn-environ:
      # Dask's default (65536) makes glibc return freed memory to the OS at once, and turns off
      # its adaptive thresholds: the FE solves, which allocate and free large arrays all the
      # time, then cost about 1.5x the CPU time per cycle. Unset: glibc's defaults, as in any
      # other process. (OMP/MKL/OPENBLAS_NUM_THREADS=1 stay Dask's.)
      MALLOC_TRIM_THRESHOLD_: null
  # Housekeeping at a slower pace: with workers on every core (2 on this 2-core machine) each
  # wake-up of a worker's, nanny's or the scheduler's event loop takes CPU and the GIL from an FE
  # task. Measured on 24 cycles with 2 local workers, alternating: 26.9 / 29.3 s against 28.9 /
  # 35.3 s with Dask's defaults (tick 20 ms, memory monitor 100 ms, system monitor 500 ms,
  # profiler every 10 ms). Nothing here uses the dashboard or the profiles.
  admin:
    tick:
      interval: 500ms
    system-monitor:
      interval: 2s
  worker:
    memory:
      monitor-interval: 1s
    profile:
      enabled: false
