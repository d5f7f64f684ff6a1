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
