"""The paper's model and recipe (Mason et al. 2022, appendix tables) on the uniform cube.

    python -m experiments.run --config=experiments/configs/default.py --workdir=runs/uniform_cube

Paper hyper-parameters: seed 17, batch 256, seq_len 10, 1000 epochs (~249k steps on
700 training trajectories), Adam 1e-3 for the networks and for the inertia, loss weights
1 (L_ae) and 1, 1, 1, 0.1 (L_dyn, L_latent_R, L_latent_pi, L_energy). At the ~1 s a step
of this 2-core CPU that is days; the paper used 8 A100s. It is the reference, not a
CPU run: use quickstart.py here. Every other config imports this one and overrides a few
fields; ``--config.training.num_steps=2000``-style overrides work for any field.

Any config trains on a box of your own through the datagen ``custom`` preset
(`datagen.custom_body`), e.g.::

    python -m experiments.run --config=experiments/configs/cpu.py --workdir=runs/custom \
        --config.dataset.generation.preset=custom --config.dataset.generation.body.half_extents=0.6,0.4,0.2 \
        --config.dataset.generation.body.inclusions='0.3,0.2,0.1,2.0,0.1;-0.2,0.1,0.05,1.0,0.08'

Its dataset directory carries a hash of the body fields (`dataset_path`), so two custom
bodies never share one.
"""

import ml_collections

from datagen import custom_body
from datagen.configs import default as datagen_default


def dataset_path(generation: ml_collections.ConfigDict) -> str:
    """Where a generated dataset lives: its defining fields in the directory name.

    Args:
      generation: a datagen config (``config.dataset.generation``).

    Returns:
      ``data/PRESET_SIMULATOR_nN_tT_sSIZE_seedS``; for preset ``custom`` the preset
      part is ``custom-ID``, ``ID`` the body's `datagen.custom_body.body_id`.
    """
    preset = generation.preset
    if preset == custom_body.PRESET_NAME:
        preset += "-" + custom_body.body_id(custom_body.BodyFields.from_mapping(generation.get("body")))
    return (
        f"data/{preset}_{generation.simulator}_n{generation.num_trajectories}"
        f"_t{generation.num_frames}_s{generation.image_size}_seed{generation.seed}"
    )


def get_config() -> ml_collections.ConfigDict:
    """Returns the default training config."""
    config = ml_collections.ConfigDict()
    config.seed = 17

    config.dataset = ml_collections.ConfigDict()
    # The datagen config that makes the dataset when config.dataset.path is not on disk.
    config.dataset.generation = datagen_default.get_config()
    config.dataset.generation.preset = "uniform_cube"
    config.dataset.path = ""  # empty: dataset_path(generation), made when missing
    config.dataset.test_fraction = 0.2
    config.dataset.val_fraction = 0.1

    config.model = ml_collections.ConfigDict()
    # "mirror": the paper's shapes; "ray": a per-pixel MLP on the body-frame viewing ray
    # (not the paper's; so3jax/networks.py, BUILD_NOTES.md "Learning").
    config.model.decoder_kind = "mirror"
    config.model.ray_decoder_width = 64  # the ray decoder's hidden units a layer
    config.model.ray_decoder_depth = 3  # and its hidden layers
    config.model.ray_decoder_octaves = 0  # Fourier features of its inputs (0: none)
    # Fourier features of the mirror decoder's six inputs (0: none, the paper's decoder;
    # so3jax/networks.py, BUILD_NOTES.md "Fourier features of the decoder's input").
    config.model.decoder_input_octaves = 0
    # The mirror decoder's two hidden layers before its spatial map (the paper's 84, 120).
    config.model.decoder_hidden = (84, 120)
    config.model.time_unit = "seconds"  # the paper's dt = 1e-3; "frames" measures time in frames
    config.model.solver = "rk4"
    config.model.rk4_substeps = 1  # RK4 steps a frame (so3jax.dynamics.rollout)
    # so3jax.layers implementations (same mathematics): "auto" takes the custom CPU
    # gradients on CPU and plain XLA on GPU (BUILD_NOTES.md, "Fast CPU layers").
    config.model.conv_impl = "auto"
    config.model.pool_impl = "auto"
    # Images per chunk of the per-example convolution blocks (same results); -1: 80 on
    # CPU, where it keeps activations in cache, and no chunking elsewhere; 0: none.
    config.model.conv_chunk_size = -1
    config.model.initial_inertia = (1.0, 1.0, 1.0)  # J at initialisation: isotropic
    # Frames the encoder sees for one rotation: the frame and the ones before it, stacked
    # on the channels (1: the paper's one-frame encoder; so3jax/model.py).
    config.model.encoder_context = 1
    # Encodings the Lie-Poisson initial state is fitted to: a least-squares line through
    # them in the tangent space, taken at their centre and rolled back with J
    # (so3jax/model.py; 2: the paper's pi_0 = J log(R_0^T R_1) / dt). Also the frames the
    # evaluation conditions on (so3jax/evaluate.py).
    config.model.initial_state_frames = 2
    # Levenberg-Marquardt iterations that refine that state against the pixels of the
    # conditioning frames, rendered through the decoder from the state's rollout
    # (so3jax/state_fit.py; evaluation only, 0: the paper's state from the encodings).
    config.model.initial_state_fit_steps = 0
    # Before the state is taken from the encodings, the odd one off by a symmetry of J (a
    # half-turn about a principal axis) is turned back to agree with the majority
    # (so3jax/state_fit.py; evaluation only, False: the paper's).
    config.model.initial_state_symmetry_check = False
    # Then the encodings further than this many radians from the window's consensus line
    # (the constant-rate path through the pair of encodings most others agree with) are
    # replaced by the line through the others (so3jax/state_fit.py; evaluation only, 0:
    # off, the paper's). Measured at 0.5 and 0.8 on the pose-first runs of four bodies and
    # not taken: each moves a few trajectories of 4,000, as many for the worse as for the
    # better (BUILD_NOTES.md, "A consensus of the window's encodings").
    config.model.initial_state_consensus_angle = 0.0
    # Angles in radians, each adding a start to that fit: the window with its encodings
    # further than the angle from its consensus line replaced. Every start is fitted and the
    # lowest pixel cost on the conditioning frames is kept (so3jax/evaluate.py; evaluation
    # only, needs initial_state_fit_steps; empty: one start).
    config.model.initial_state_consensus_starts = ()
    # This many more starts: of the lines of constant rate through each pair of the
    # window's encodings, those whose unfitted rollouts draw the conditioning frames best
    # (so3jax/state_fit.py; evaluation only, needs initial_state_fit_steps; 0: none).
    config.model.initial_state_pair_starts = 0
    # 2 or 4: the start that fit kept is fitted again to the conditioning frames and their
    # rolls by quarter turns, each against the decoder at the rolled pose (the camera's roll
    # is an exact symmetry of the frames; so3jax/state_fit.py; evaluation only, needs
    # initial_state_fit_steps; 1: the frames alone).
    config.model.initial_state_fit_rolls = 1
    # "lie_poisson" (the model) or the paper's baselines "lstm" and "neural_ode"
    # (so3jax/baselines.py; configs lstm.py and neural_ode.py).
    config.model.dynamics = "lie_poisson"
    # The paper's leaky decoder: unpools every frame, predicted ones included, with the
    # encoder's pooling indices of the ground-truth frame. Only to measure the leak
    # (configs/leaky_decoder.py); never a default.
    config.model.unpool_with_ground_truth_indices = False

    config.loss_weights = ml_collections.ConfigDict()
    config.loss_weights.ae = 1.0
    config.loss_weights.dyn = 1.0
    config.loss_weights.latent_rotation = 1.0
    config.loss_weights.latent_momentum = 1.0
    config.loss_weights.energy = 0.1
    config.loss_weights.latent_vector = 1.0  # the baselines' latent MSE (unused by the model)

    config.recipe = ml_collections.ConfigDict()
    config.recipe.ae_warmup_steps = 0  # the paper trains every term from the start
    config.recipe.dynamics_ramp_steps = 0
    # Window-length curriculum "start_step:seq_len,...", e.g. "0:5,1500:10" (empty: always
    # training.seq_len). Validation always uses training.seq_len.
    config.recipe.seq_len_curriculum = ""

    # Pose-first training (so3jax/pose_init.py): before the paper's losses, find every
    # frame's pose from pixels (a splat body, an SO(3) grid search with a Viterbi path per
    # trajectory, a rigid-body trajectory fit), fit J to the poses, regress the encoder onto
    # them and train the decoder from them; then fine-tune with the paper's losses. Off in
    # the paper's recipe; experiments/configs/pose.py turns it on.
    config.pose_init = ml_collections.ConfigDict()
    config.pose_init.enabled = False
    config.pose_init.search_trajectories = 10  # training trajectories of the EM
    config.pose_init.label_trajectories = 0  # trajectories labelled for the encoder (0: all)
    # Fit J afresh to every labelled trajectory's grid path (else held at the refinement's,
    # which ten trajectories fit); the model's J is then that fit's.
    config.pose_init.label_fit_inertia = False
    config.pose_init.grid_size = 4608  # super-Fibonacci SO(3) grid (0.13 rad to the nearest point)
    config.pose_init.num_neighbours = 32  # transitions a grid point allows in the Viterbi path
    config.pose_init.num_splats = 128
    config.pose_init.search_rounds = 20
    # Independent random starts of the EM, each run pose_restart_rounds rounds; the one
    # whose body best fits the frames at its poses goes on (so3jax.pose_search.SearchSpec).
    config.pose_init.search_restarts = 3
    config.pose_init.search_restart_rounds = 6
    config.pose_init.smoothness_weight = 20.0  # x squared transition angle, against 1e3 x MSE
    config.pose_init.refine_steps = 600  # photometric refinement of trajectories, J and splats
    config.pose_init.amortise_steps = 6000  # cosine-decayed Adam steps of encoder and decoder
    config.pose_init.amortise_encoder_steps = 0  # then steps of the encoder alone (cheaper)
    config.pose_init.amortise_batch = 64
    config.pose_init.roll_augmentation = False  # camera-roll augmentation of the encoder's frames
    # Rounds of self-training after the amortisation: the encoder encodes every labelled
    # trajectory, a rigid-body rollout is fitted through the encodings, and the encoder
    # regresses alone onto those rollouts (so3jax.pose_init.relabel).
    config.pose_init.relabel_rounds = 0
    config.pose_init.relabel_encoder_steps = 12000
    config.pose_init.relabel_learning_rate = 3e-4
    # Keep the stages' J through the fine-tuning (the paper's losses moved it away from the
    # truth: BUILD_NOTES.md, "Learning: pose discovery").
    config.pose_init.hold_inertia = True
    # Keep the amortised encoder through the fine-tuning too: the paper's losses moved its
    # poses from 0.15 to 0.38 rad on the uniform prism; held, validation 30-step MSE 40.9
    # against 49.3 (BUILD_NOTES.md, "Learning: pose discovery").
    config.pose_init.hold_encoder = True

    # The decoder alone after the fine-tuning, on the reconstruction loss at the encoder's
    # own rotations of the training frames (so3jax/decoder_refit.py); the encoder and J
    # stay as they are. 0 steps: none, as in the paper's recipe.
    config.decoder_refit = ml_collections.ConfigDict()
    config.decoder_refit.steps = 0
    config.decoder_refit.batch_size = 64
    config.decoder_refit.learning_rate = 3e-4  # peak of a cosine decay to 1 % over the steps
    config.decoder_refit.checkpoint_every = 500
    # Then rounds of rigid-body windows fitted to the training frames' pixels through the
    # decoder, and the decoder trained at their rotations (so3jax/decoder_refit.py). 0: none.
    config.decoder_refit.rigid_rounds = 0
    config.decoder_refit.rigid_steps = 4000  # Adam steps a round
    config.decoder_refit.rigid_learning_rate = 1e-3  # a round's peak, cosine decay to 1 %
    config.decoder_refit.rigid_window = 24  # frames a window
    config.decoder_refit.rigid_stride = 3  # every third frame of a window enters its fit
    config.decoder_refit.rigid_fit_steps = 3  # Levenberg-Marquardt iterations a window
    # A window whose fitted path is on median further than this from its encodings (a fit
    # that left its basin) keeps its encodings; radians.
    config.decoder_refit.rigid_max_angle = 0.3
    # A window's state before its pixel fit: from its five middle encodings ("middle"), a
    # rigid-body rollout through all of them ("trajectory", for windows too long for the
    # first), or the pose-first stage's last labels, rigid-body paths with the model's J
    # ("labels": the second's start at a small part of its cost; needs config.pose_init.enabled).
    config.decoder_refit.rigid_start = "middle"
    # Then the encoder alone regressed onto the last round's labels, the chordal loss of the
    # pose-first amortisation (so3jax/decoder_refit.py): Adam steps (0: none; needs a round)
    # and their peak step size (a cosine decay to 1 %).
    config.decoder_refit.encoder_steps = 0
    config.decoder_refit.encoder_learning_rate = 3e-4

    config.optimizer = ml_collections.ConfigDict()
    config.optimizer.learning_rate_networks = 1e-3
    config.optimizer.learning_rate_dynamics = 1e-3  # the paper's learning_rate_dyn
    config.optimizer.lr_schedule = "constant"
    config.optimizer.lr_warmup_steps = 0

    config.training = ml_collections.ConfigDict()
    config.training.batch_size = 256
    config.training.seq_len = 10
    config.training.num_epochs = 1000
    config.training.num_steps = -1  # > 0 overrides num_epochs
    config.training.log_every = 50
    config.training.eval_every = 1000
    config.training.checkpoint_every = 1000
    config.training.keep_checkpoints = 3
    config.training.val_windows = 1024

    # experiments.evaluate: every method is scored on the same frames, first_scored_frame ..
    # first_scored_frame + horizon - 1 of each trajectory, conditioned on the frames just
    # before them (2 for the model, 9 for the LSTM, 1 for the Neural ODE, as the paper).
    config.eval = ml_collections.ConfigDict()
    config.eval.first_scored_frame = 9
    config.eval.horizon = 30

    config.distributed = ml_collections.ConfigDict()
    # Multi-host: every host runs the same command with these set (or with the
    # cluster's environment variables, which jax.distributed.initialize reads).
    config.distributed.enabled = False
    config.distributed.coordinator_address = ""
    config.distributed.num_processes = 0
    config.distributed.process_id = -1
    return config
