"""Table 1 in the paper's sampled time convention: ``dt * (ceil(T / dt) + 1)``, both in ``table1.md``."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from rhcast.errors import ConfigError
from rhcast.tools.paper import CELLS, PaperConfig, run_paper, sampled_times, summarize, table1_markdown
from rhcast.tools.sweep import LocalPool

#: dt = 0.5 so that the grid is not the integers
TINY = replace(CELLS["15"], name="tiny", n=7, p=0.6, dt=0.5)


def test_sampled_time_is_the_next_sample_after_the_interval():
    # T in ((k - 1) dt, k dt] ends its interval at the sample k dt and is reported one sample
    # later; a time exactly on a sample (probability zero but for the source) ends there
    np.testing.assert_array_equal(sampled_times([0.0, 0.2, 0.5, 0.51, 0.99, 1.0, math.inf], 0.5),
                                  [0.5, 1.0, 1.0, 1.5, 1.5, 1.5, math.inf])
    np.testing.assert_array_equal(sampled_times([2.06, 4.59], 1.0), [4.0, 6.0])


@pytest.fixture(scope="module")
def result():
    return run_paper(PaperConfig(trials=4, seed=2, cells=(TINY,)), backend=LocalPool(2))


def test_summary_in_the_sampled_convention(result):
    cont, samp = summarize(result), summarize(result, time_convention="sampled")
    assert (cont["time_convention"], samp["time_convention"]) == ("continuous", "sampled")
    for m in TINY.methods:
        recs = result.trials["tiny"]
        # from the informed times, independently of the report's code
        stages = []
        for r in recs:
            t = np.sort(r.methods[m].informed_times)
            stages.append([t[math.ceil(f * 7 / 100) - 1] for f in (20, 40, 60, 80, 100)])
        stages = np.array(stages)
        grid = 0.5 * np.ceil(stages / 0.5) + 0.5  # the first sample at or after T, then one more
        np.testing.assert_allclose(cont["tiny"][m], stages.mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose(samp["tiny"][m], grid.mean(axis=0), rtol=1e-12)
        assert samp["conventions"] == cont["conventions"]
        assert samp["conventions"]["sampled"]["tiny"][m]["mean"] == samp["tiny"][m]
        # on the grid every stage time is a multiple of dt
        assert all(abs(v / 0.5 - round(v / 0.5)) < 1e-9 for v in grid.ravel())
    assert samp["gains"]["tiny"]["rmc"]["100%"]["gain"] == pytest.approx(
        (np.mean(samp["tiny"]["open_loop"][-1]) - samp["tiny"]["rmc"][-1]) / samp["tiny"]["rmc"][-1])


def test_markdown_shows_both_conventions_the_chosen_one_first(result):
    md = table1_markdown(summarize(result, time_convention="sampled"))
    first, second = md.index("### Sampled (the paper's convention)"), md.index("### Continuous time")
    assert first < second
    assert "(the statistics below use it)" in md[first:second]
    md = table1_markdown(summarize(result))
    assert md.index("### Continuous time") < md.index("### Sampled")
    with pytest.raises(ConfigError, match="time_convention must be one of continuous, sampled; got 'grid'"):
        summarize(result, time_convention="grid")
