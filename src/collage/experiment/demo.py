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
# Trained where the learning curves say retrieval pays (docs/results.md, "Learning curves on the
# tier": Visual, NA-Fusion and COLLAGE are below BC at 600-2,000 steps; at 6,000 COLLAGE+T
# leads it), with the curves' smaller transformer; snapshots at the old 1,000-step budget.

[run]
name = "demo"
# BC, uniform fusion (what the weights must beat), COLLAGE and COLLAGE+T: a fifth method
# (Visual, STRAP) would take the demo past 15 minutes on 2 cores; its curve is in docs/results.md.
methods = ["bc", "na-fusion", "collage", "collage-fallback"]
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

# The curves' transformer (embed 64, 2 layers: 63 steps/s against the cpu profile's 23
# on one quiet core), for every method and the references.
[policy.model]
embed_dim = 64
num_layers = 2
lowdim_hidden = 64

[policy.train]
steps = 6000
batch_size = 32

[eval]
episodes = 20
max_steps = 300
at_steps = [1000]
"""

# Printed under the demo's table: what one seed can and cannot say, and where more is.
DEMO_EVIDENCE = (
    "One training seed and 20 rollouts per cell: the table shows the pipeline and the "
    "methods at work, not evidence; a difference whose interval holds 0 is not separated "
    "from it. The multi-seed evidence (3 seeds x 20 rollouts, 5 targets, learning curves "
    "to 6,000 steps, a positive and a chance control) is in docs/results.md."
)
