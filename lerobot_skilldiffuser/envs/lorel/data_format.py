"""The LOReL data format, defined once: what `lorel-collect` writes, `skilldiffuser-convert lorel`
reads and the rebuilt Sawyer env observes.

A LOReL release (or a `lorel-collect` output) is a directory with
    data.hdf5    sim/ims (N, T, H, W, 3 * views) float32 in [0, 1], the frame before action t
                 (render / PIXEL_SCALE); sim/actions (N, T, 5); sim/state (N, T, D), MuJoCo qpos
    labels.csv   one row per episode: EPISODE_COLUMN, then the robot's label column(s)
The Sawyer file has one 64x64 view and the 15-d qpos below; the Franka file has 4 views stacked
along the channels and an undocumented state.

Pure Python (no MuJoCo), so that configs and converters can import it cheaply.
"""

HDF5_FILE, LABELS_FILE = "data.hdf5", "labels.csv"
IMAGES_KEY, ACTIONS_KEY, STATES_KEY = "sim/ims", "sim/actions", "sim/state"

EPISODE_COLUMN = "Episode Number"
LABEL_COLUMNS: dict[str, tuple[str, ...]] = {  # by robot
    "sawyer": ("Text Description",),
    "franka": ("Text Description 1", "Text Description 2"),
}
CAMERA_VIEWS: dict[str, int] = {"sawyer": 1, "franka": 4}  # by robot

PIXEL_SCALE = 255.0  # stored pixels are render / PIXEL_SCALE
RGB_CHANNELS = 3
IMAGE_SIZE = 64  # Sawyer frames are IMAGE_SIZE x IMAGE_SIZE
ACTION_DIM = 5
EPISODE_LENGTH = 20  # steps per collected episode

# The control rate: MuJoCo advances FRAME_SKIP steps of TIMESTEP_S per action.
FRAME_SKIP = 5
TIMESTEP_S = 0.0025
FPS = round(1 / (FRAME_SKIP * TIMESTEP_S))  # 80

# qpos layout of the Sawyer scene, which is also the stored state.
SAWYER_STATE_NAMES = [
    *(f"sawyer_joint_{joint}" for joint in range(7)),
    "right_finger",
    "left_finger",
    "white_mug_x",
    "white_mug_y",
    "black_mug_x",
    "black_mug_y",
    "faucet_angle",
    "drawer_slide",
]
STATE_DIM = len(SAWYER_STATE_NAMES)
WHITE_MUG_X, WHITE_MUG_Y, BLACK_MUG_X, BLACK_MUG_Y, FAUCET, DRAWER = (
    SAWYER_STATE_NAMES.index(name)
    for name in ("white_mug_x", "white_mug_y", "black_mug_x", "black_mug_y", "faucet_angle", "drawer_slide")
)
# xyz delta of the hand, a rotation the env ignores (stored random), gripper (+1 closes, -1 opens).
SAWYER_ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "rotation_unused", "gripper"]

# Where the mugs are drawn around, by the collection reset and by the evaluation resets (x, y).
MUG_CENTER = (-0.2, 0.65)
