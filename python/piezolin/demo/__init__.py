"""``piezolin demo``: piezolin end to end on the simulated actuator, the real daemon against
plant processes.

- ``complete.run_complete`` (``piezolin demo``, ``make demo``): the model calibrated with
  ``piezolin calibrate``, then uncompensated, hysteresis-only and complete compensation on a
  sine, a held step and a sweep of sines;
- ``paper.run_paper`` (``piezolin demo --paper``): the paper's experiment, a Bouc-Wen model
  identified from a sine and the sine tracked with and without it.
"""

from piezolin.demo.complete import FULL, QUICK, Schedule, run_complete
from piezolin.demo.paper import run_paper
from piezolin.demo.runs import Progress

__all__ = ["FULL", "QUICK", "Progress", "Schedule", "run_complete", "run_paper"]
