"""Action ids of docs/CONVENTIONS.md, as the agent sees them (``envs/actions.py`` mirrors them).

An action is ``(id: int32, point: float32[3])``; the point is used by the interactions only.
``cavr_jax.planning`` has its own planner-internal codes (0..3); ``PLANNER_TO_ACTION`` maps them
to these ids (its ``NO_ACTION`` has no id here and maps to ``-1``).
"""

MOVE_AHEAD = 0
ROTATE_LEFT = 1
ROTATE_RIGHT = 2
LOOK_UP = 3
LOOK_DOWN = 4
PICKUP = 5
DROP = 6
OPEN_CLOSE = 7
DONE = 8
NUM_ACTIONS = 9
NAMES = (
    "move_ahead",
    "rotate_left",
    "rotate_right",
    "look_up",
    "look_down",
    "pickup",
    "drop",
    "open_close",
    "done",
)

# planning.MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT, NO_ACTION -> CONVENTIONS ids.
PLANNER_TO_ACTION = (MOVE_AHEAD, ROTATE_LEFT, ROTATE_RIGHT, -1)

# Movement geometry of the actions (CONVENTIONS.md).
MOVE_STEP_M = 0.25
ROTATE_STEP_DEG = 90.0
LOOK_STEP_DEG = 30.0
PITCH_MIN_DEG = -60.0
PITCH_MAX_DEG = 30.0
