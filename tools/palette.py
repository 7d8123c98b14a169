"""One palette for everything a person looks at: report figures (matplotlib) and the
Rerun view (RGB tuples). A robot, an obstacle or a CBF row family has the same colour
in trajectories.png, snapshots.png and the live viewer.

Colours are 0-255 RGB tuples; ``mpl(c)`` turns one into matplotlib's 0-1 form.
"""

from __future__ import annotations

# Robots: matplotlib's tab10 order (robot i -> ROBOTS[i % 10]), the colour of its path,
# its disc and its id label, in the report and in the viewer.
ROBOTS: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)
FORMATION = (60, 60, 60)  # the robots' polygon and the virtual agents
SHEET = (70, 130, 200)  # sheet springs at rest (tension is drawn yellow -> red)
OBSTACLE = (140, 90, 40)  # obstacle discs
OBSTACLE_MARGIN = (140, 90, 40)  # the D_min circle around an obstacle (drawn dashed / thin)
TARGET = (0, 0, 0)  # P_T
REACHED = (0, 150, 0)  # the t_reached marker

# CBF row families (services.controller.cbf_rows.KINDS) and their plots
ROWS = {"agent_agent": (255, 150, 0), "agent_obstacle": (230, 30, 30),
        "virtual_obstacle": (200, 0, 200), "overstretch": (30, 110, 255), "speed": (0, 160, 160)}
ERRORS = {"gamma": (31, 119, 180), "e_s": (255, 127, 14), "e_theta": (44, 160, 44),
          "|e_g|": (214, 39, 40)}
# CBF forms (campaign figures): the sound rows, the paper's printed rows, no CBF
FORMS = {"sound": (44, 160, 44), "paper": (255, 127, 14), "none": (127, 127, 127)}
TIMING = {"qp_ms": (31, 119, 180), "tick_ms": (255, 127, 14)}


def robot(i: int) -> tuple[int, int, int]:
    return ROBOTS[i % len(ROBOTS)]


def mpl(c: tuple[int, int, int]) -> tuple[float, float, float]:
    """An RGB tuple as matplotlib wants it (0..1)."""
    return (c[0] / 255, c[1] / 255, c[2] / 255)
