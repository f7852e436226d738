"""toolchain.research.rough_scale: the shipped Rough's hills against coarser fields with the same facet
statistic (issue 18)."""

import pytest


def _script():
    from toolchain.research import rough_scale

    return rough_scale


def test_coarser_fields_with_the_same_facets_have_bigger_hills(capsys):
    rs = _script()
    from sim.physics.terrain import ROUGH_SPACING_M, rough

    shipped = rs.scale_stats(rough(0).heights_m, ROUGH_SPACING_M)
    coarse = rs.scale_stats(rough(0, spacing_m=0.5, correlation_m=0.8, fine_share=0).heights_m, 0.5)
    for st in (shipped, coarse):  # both solved for the paper's 44 degrees
        assert st["facet_mean_deg"] == pytest.approx(44.0, abs=0.5)
    # docs/sim.md: heights one bar length apart differ by about b/4 at the median on the shipped
    # field; the coarser grid at the same facet statistic has hills nearer the paper's b/2
    assert 0.2 < shipped["dh_median_b"] < 0.3
    assert coarse["dh_median_b"] > 1.5 * shipped["dh_median_b"]
    assert rs.main([]) == 0
    out = capsys.readouterr().out
    assert "| shipped | 0.25 | 0.4 | 0.3 | 44 ± 15 | 0.24 b |" in out
    assert out.count("| coarser |") == len(rs.ALTERNATIVES)
