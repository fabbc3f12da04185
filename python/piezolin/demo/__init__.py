"""``piezolin demo``: piezolin end to end on the simulated actuator, the real daemon against
plant processes.

- ``complete.run_complete`` (``piezolin demo``, ``make demo``): the model calibrated with
  ``piezolin calibrate``, then uncompensated, hysteresis-only and complete compensation on a
  sine, a held step and a sweep of sines;
- ``paper.run_paper`` (``piezolin demo --paper``): the paper's experiment, a Bouc-Wen model
  identified from a sine and the sine tracked with and without it;
- ``xy.run_xy`` (``piezolin demo --xy``): a raster on a simulated XY actuator whose axes are
  coupled, each axis calibrated and the coupling identified through the daemon:
  uncompensated, hysteresis only, complete, and complete with the coupling removed.
"""

from piezolin.demo.complete import FULL, QUICK, Schedule, run_complete
from piezolin.demo.paper import run_paper
from piezolin.demo.runs import Progress
from piezolin.demo.xy import XY_FULL, XY_QUICK, run_xy

__all__ = ["FULL", "QUICK", "XY_FULL", "XY_QUICK", "Progress", "Schedule", "run_complete", "run_paper", "run_xy"]
