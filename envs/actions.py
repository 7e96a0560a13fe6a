"""Action ids of the simulator (docs/CONVENTIONS.md; `cavr_jax/actions.py` mirrors them)."""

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
NAMES = ("move_ahead", "rotate_left", "rotate_right", "look_up", "look_down", "pickup", "drop",
         "open_close", "done")
