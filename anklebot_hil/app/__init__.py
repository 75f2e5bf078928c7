"""Applications: the CLI and what it runs (demo, service, study, monitor, doctor).

Importing this package sets one BLAS/OpenMP thread for the process and the children it spawns
(``setdefault``: a value already in the environment wins), before numpy is first imported by the
``anklebot-hil`` entry point. The only BLAS work is small (the observers' DAREs, tens of states),
which threads do not speed up; on a 2-core lab PC or a loaded host OpenBLAS's worker threads only
compete with the control loop and with each other (the I/O process, the study's workers). Measured
(2026-12-17, 2-core VM): one observer-bank build 0.11-0.13 s either way on a quiet host, 0.7-3.4 s
with the default threads and 0.37-0.75 s with one beside two CPU hogs; the gains are bit-identical.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
