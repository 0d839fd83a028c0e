"""Small helpers shared by the experiment scripts (versions, progress, paper numbers)."""

from __future__ import annotations

#: SPEC §8: the paper's published corner overshoots [m] (DMSAC at k = 500 not printed).
PAPER_OVERSHOOTS = {
    "DSAC": {"500": [0.031, 0.030, 0.030], "200": [0.080, 0.083, 0.083]},
    "DMSAC": {"500": None, "200": [0.095, 0.112, 0.094]},
}
#: The four paper cases: (figure number, controller, stiffness, file stem).
PAPER_CASES = [
    (1, "DSAC", 500.0, "fig1_dsac_nominal"),
    (2, "DMSAC", 500.0, "fig2_dmsac_nominal"),
    (3, "DSAC", 200.0, "fig3_dsac_uncertain"),
    (4, "DMSAC", 200.0, "fig4_dmsac_uncertain"),
]


