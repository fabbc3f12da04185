import numpy as np
import pytest

import piezolin as pl

PAPER = {"dp": 1.6, "a": 0.9, "b": 0.008, "gamma": 0.008}


@pytest.fixture
def paper() -> pl.BoucWen:
    return pl.BoucWen(**PAPER)


def sine(amp: float, f: float, fs: float, periods: float) -> np.ndarray:
    n = int(round(periods * fs / f))
    return amp * np.sin(2 * np.pi * f * np.arange(n) / fs)
