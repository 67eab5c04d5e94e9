"""The embedded default experiment that `collage demo` (and `make demo`) runs.

configs/demo.toml holds the same text (a test keeps them identical), so a user can copy
it and edit. Sized for a 2-core machine: about 20 minutes from a fresh clone, data
generation included (README.md, "The demo").
"""

DEMO_CONFIG = """\
# collage demo: COLLAGE on Meta-World at CPU size (what `make demo` runs).
# Prior: 12 ML45 train tasks x 8 demos; targets: 5 demos each of the ML45 test tasks
# door-lock and door-unlock.
# Policies read low-dimensional state; images (64x64) feed the visual, motion and
# shape retrieval encoders. Full benchmark: configs/metaworld-ml45.toml.

[run]
name = "demo"
methods = ["bc", "visual", "na-fusion", "collage"]
seeds = [0]
workers = 2

[data]
source = "metaworld"
prior_tasks = [
  "door-open", "door-close", "drawer-open", "drawer-close", "window-open",
  "window-close", "handle-press", "handle-pull", "lever-pull", "faucet-open",
  "faucet-close", "button-press",
]
target_tasks = ["door-lock", "door-unlock"]
prior_demos = 8
target_demos = 5
image_size = 64
seed = 0

# Encoders at the images' size; small point clouds and training samples keep the
# encoders trained on the prior CPU-sized.
[features.visual]
image_size = 64

[features.motion]
size = 64
epochs = 2
max_train_frames = 1024

[features.shape]
num_points = 256
sa1 = [64, 0.2, 16]
sa2 = [16, 0.4, 16]
decoder_points = 256
embed_dim = 128
epochs = 2
max_train_frames = 1024

[segment]
epsilon = 0.005
min_length = 20

[retrieval]
k = 40

[weighting]
epochs = 10
temperature = 2.0

[policy]
profile = "cpu"

[policy.train]
steps = 1000
batch_size = 32

[eval]
episodes = 20
max_steps = 300
"""
