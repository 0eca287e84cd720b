"""Pose-first training (so3jax/pose_init.py) on any dataset: the method that finds the pose.

    python -m experiments.run --config=experiments/configs/pose.py:uniform_prism --workdir=runs/pose/uniform_prism
    python -m experiments.evaluate --workdir=runs/pose/uniform_prism

The argument after ':' is a datagen preset (uniform_prism, uniform_cube, nu_prism,
nu_cube, or custom with ``--config.dataset.generation.body.*``); the dataset is the
paper-size 1000 x 100-frame one of that preset. Before the paper's five losses, the run
finds every training frame's pose from pixels (a splat body by hard EM over an SO(3) grid
with a Viterbi path per trajectory, then rigid-body trajectories and one J fitted through
the poses and refined against the pixels), regresses the paper's encoder (here seeing each
frame with the four before it) onto the poses and trains the paper's decoder from them,
then regresses the encoder alone for as many steps again; then the encoder relabels every
trajectory (a rigid-body rollout fitted through its own encodings) and regresses alone
onto those labels; J starts from the fit; then it fine-tunes the model with the paper's
losses, and refits the decoder alone at the encoder's rotations. Time is measured in frames
(so3jax.model), so J's scale, which images cannot fix, is set to unit trace. Figures and
times on 2 CPU cores: README.md, "Results".
"""

from experiments.configs import default


def get_config(preset: str = "uniform_prism"):
    """Returns the pose-first config on the datagen preset ``preset``."""
    config = default.get_config()
    config.dataset.generation.preset = preset
    config.model.time_unit = "frames"
    # An encoded pair off by the body's symmetry implies up to pi rad a frame; one RK4 step
    # a frame diverges there (so3jax.dynamics.rollout), four do not.
    config.model.rk4_substeps = 4
    # The encoder sees each frame with the four before it (so3jax.model): a box seen
    # face-on looks the same turned by its face's symmetry, the frames before it do not.
    # Chosen on validation (uniform prism and nu cube: residual, speed, 30-step MSE and
    # floor all lower than with one frame; BUILD_NOTES.md, "An encoder of five frames").
    config.model.encoder_context = 5
    config.pose_init.enabled = True
    # Chosen on validation (uniform prism and nu cube: residual, 30-step MSE and floor all
    # lower than at 6000; BUILD_NOTES.md, "A longer amortisation of the encoder").
    config.pose_init.amortise_steps = 12000
    # Then 12000 steps of the encoder's regression alone (about 1.6x the joint step's rate):
    # chosen on validation (uniform prism and nu cube: residual, fraction within 0.2 and
    # floor lower on both, 30-step MSE 50.51 against 57.32 on the nu cube and 32.95 against
    # 32.55 on the prism; BUILD_NOTES.md, "The encoder's regression alone"). 10000, to make
    # room for the decoder refit, cost the uniform prism's validation residual 0.093 against
    # 0.086 (BUILD_NOTES.md, "The decoder refit").
    config.pose_init.amortise_encoder_steps = 12000
    # Then one round of relabelling: a rigid-body rollout fitted through the encoder's own
    # encodings of every labelled trajectory, and 12000 more steps of the encoder alone on
    # those. Chosen on validation (uniform prism, nu prism and nu cube: residual, fraction
    # within 0.2 and floor lower on all three, 30-step MSE lower on two and 0.4 % higher on
    # the nu prism; BUILD_NOTES.md, "The encoder relabels its own trajectories").
    config.pose_init.relabel_rounds = 1
    # The rollout's initial state fitted to the last five encodings (so3jax/model.py), in
    # the fine-tuning and the evaluation. Chosen on validation (uniform prism: 30-step MSE
    # 22.53 against 31.04 with the paper's two frames, floor 6.11 against 6.23;
    # BUILD_NOTES.md, "An initial state from five encodings").
    config.model.initial_state_frames = 5
    # At evaluation, that state refined against the nine conditioning frames' pixels through
    # the decoder (so3jax/state_fit.py). Chosen on validation (uniform prism, the decoder
    # refit's variables: 30-step MSE 22.76 -> 9.13, 9.17 and 9.16 at 3, 5 and 8 iterations;
    # BUILD_NOTES.md, "The state fitted to the pixels"). With the sharper decoder of the
    # rounds, 10: a start far off (a flipped encoding, a wrong rate) needs more than five
    # iterations to come in. Chosen on validation against 5: the uniform cube's 30-step MSE
    # 5.61 -> 4.96, the uniform prism's 3.60 -> 3.61 (its training split 3.98 -> 3.63);
    # BUILD_NOTES.md, "Four rounds, and the state's fit given ten iterations".
    config.model.initial_state_fit_steps = 10
    # Before that, an encoding of the state's five off by a half-turn about a principal axis
    # of J (a symmetry Euler's equations carry along, which no fit leaves) turned back to
    # agree with the majority (so3jax/state_fit.py). Chosen on validation (uniform prism:
    # 30-step MSE 7.64 -> 6.35, one of 100 trajectories changed, 135.9 -> 6.5; train 6.60 ->
    # 6.56; BUILD_NOTES.md, "The encoder's gross misses, and the state taken from them").
    # The majority is taken against the window's medoid, not its middle: on the nu cube's
    # validation split a middle 2.1 rad off made one trajectory 37.0 -> 99.6, the medoid
    # leaves it (the uniform prism's, nu prism's and custom box's unchanged; BUILD_NOTES.md,
    # "The reference of the majority").
    config.model.initial_state_symmetry_check = True
    # Then a second start for the fit: the window with its encodings further than 0.5 rad
    # from its consensus line replaced (so3jax/state_fit.py); both are fitted and the lower
    # pixel cost on the conditioning frames is kept (so3jax/evaluate.py). Chosen on
    # validation over four bodies' runs (uniform cube 5.40 -> 4.91, nu cube 3.85 -> 3.61,
    # nu prism and custom box unchanged: 2 of 400 trajectories better, none worse; 0.3 ties
    # it), then on the nu prism's training split against 0.3 (4.88 -> 4.69 against 4.70:
    # none worse against one); BUILD_NOTES.md, "Consensus starts chosen by the pixels").
    config.model.initial_state_consensus_starts = (0.5,)
    # And a third: the line of constant rate through the pair of the window's encodings
    # whose unfitted rollout draws the conditioning frames best (so3jax/state_fit.py). A
    # window with three of its five encodings grossly off has no consensus; two right ones
    # still draw the frames. Chosen on validation at four rounds (uniform cube 30-step MSE
    # 4.58 -> 3.09, its worst trajectory 151.6 -> 3.2, no other moved by 0.05; uniform
    # prism 3.03 and nu prism 3.30 unchanged; two such starts the same as one on all three);
    # BUILD_NOTES.md, "A start from a pair of the window's encodings".
    config.model.initial_state_pair_starts = 1
    # The start the fit kept, fitted again (ten more iterations) to the conditioning frames
    # and their three quarter-turn rolls, each against the decoder at R_z(k pi/2) R: the
    # camera's roll is an exact symmetry of the frames, and the decoder's errors, which
    # depend on the pose and had steered the state (the fit from the aligned true state
    # drifted 0.099 rad by step 30, the true state's rollout 0.020), average out
    # (so3jax/state_fit.py). Chosen on validation at four rounds with the pair start:
    # uniform prism 30-step MSE 3.03 -> 2.79 (two rolls, a quarter turn) -> 2.49 (four), uniform cube
    # 3.09 -> 2.34, nu prism 3.30 -> 2.46; every start fitted with the rolls gave the
    # uniform prism's 2.49 too, at twice the cost; BUILD_NOTES.md, "The fit with the
    # frames' quarter-turn rolls".
    config.model.initial_state_fit_rolls = 4
    # After the fine-tuning, the decoder alone on the encoder's own rotations
    # (so3jax/decoder_refit.py; 515 s with the cores shared). Chosen on validation (nu prism, with the
    # state fitted to the pixels: floor 5.43, 5.21 and 4.93 at 3000, 6000 and 12000 steps,
    # 30-step MSE 9.10, 8.97 and 8.40; longer did not fit the 60-minute budget's margin;
    # BUILD_NOTES.md, "The state fitted to the pixels").
    config.decoder_refit.steps = 12000
    # Its peak step size (Adam, a cosine decay to 1 %): chosen on validation (nu cube, the
    # default's checkpoint, the refit rerun at each rate: 30-step MSE 5.68, 5.26, 4.89, 4.60
    # and 4.90 at 3e-4, 1e-3, 2e-3, 4e-3 and 8e-3, floor 5.44, 4.98, 4.72, 4.45 and 4.56; the
    # same time a step; BUILD_NOTES.md, "The refit's step size").
    config.decoder_refit.learning_rate = 4e-3
    # Then a rigid-body round (config.decoder_refit.rigid_rounds, so3jax/decoder_refit.py):
    # 4000 more steps at the rotations of rigid-body windows fitted to every fourth frame's
    # pixels. Chosen on validation: the 30-step MSE 5.59 -> 5.07 (uniform prism), 6.62 ->
    # 5.92 (uniform cube), 4.60 -> 4.29 (nu cube), 5.69 -> 5.13 (nu prism), the floor lower
    # on all four; the untuned custom box's windows failed until only the five encodings a
    # window's start comes from were turned to agree by the symmetries, and with that 4.94 ->
    # 4.53 (BUILD_NOTES.md, "The decoder's pose bias, and a rigid-body round").
    # Four rounds: each refits the paths through the decoder the last one trained and trains
    # it 4000 more steps on them. Chosen on validation, on copies of the uniform prism's run
    # continued (30-step MSE 3.61, 3.37, 3.03, 3.04 at 2, 3, 4 and 6 rounds, the state's fit
    # at 10 iterations) and the uniform cube's (4.96 -> 4.58 at 4 against 2); about 80 s a
    # round on idle cores of an AVX-512 EPYC (BUILD_NOTES.md, "Four rounds, and the state's
    # fit given ten iterations").
    config.decoder_refit.rigid_rounds = 4
    # The round's window is the whole trajectory (100 frames, clipped to the trajectories'
    # length), started from the pose-first stage's last labels: six numbers over a whole
    # trajectory cannot follow the decoder's pose bias as windows of 24 did. Chosen on
    # validation against the windows of 24 from the middle: the uniform prism's 30-step MSE
    # 5.05 -> 4.17 and the custom box's 4.53 -> 3.95; the nu prism's 5.13 -> 4.44 and the
    # uniform cube's 5.92 -> 5.40 and the nu cube's 4.29 -> 3.85 since; the round 188 s on
    # the nu prism (BUILD_NOTES.md, "The whole-trajectory round from the labels, the default").
    config.decoder_refit.rigid_window = 100
    config.decoder_refit.rigid_start = "labels"
    config.decoder_refit.rigid_stride = 4
    # A second such round, then the encoder alone regressed onto the last round's paths
    # (3000 steps at 3e-4, the relabel round's rate; so3jax/decoder_refit.py): the rounds'
    # paths are nearer the truth than the encodings, and the decoder they train draws each
    # view at them. Chosen on validation against one round (BUILD_NOTES.md, "The encoder
    # regressed onto the rounds' paths"): the second round lowers every 30-step median; the
    # regression lowers the floor and the pose residual (the nu prism's 3.62 -> 3.23 and
    # 0.105 -> 0.084 rad) and moves the 30-step mean only through a few windows whose
    # encodings start the state's fit in another basin, either way (the uniform cube's
    # 5.04 -> 3.58, the nu cube's 3.29 -> 4.38, the nu prism's 3.89 unchanged).
    config.decoder_refit.encoder_steps = 3000
    config.decoder_refit.encoder_learning_rate = 3e-4
    # The decoder's two hidden layers widened from the paper's 84 and 120 to 256 and 512 (the
    # decoder still sees the rotation alone). Chosen on validation (uniform prism, one command
    # from a clean workdir each: floor 3.74 against 4.42, 30-step MSE 7.64 against 8.43, the
    # pose and J unchanged to every digit; BUILD_NOTES.md, "A sharper decoder, and what the
    # pixel fit asks of it").
    config.model.decoder_hidden = (256, 512)
    config.optimizer.learning_rate_networks = 3e-4
    config.optimizer.learning_rate_dynamics = 3e-4
    config.optimizer.lr_warmup_steps = 100
    config.training.batch_size = 32
    config.training.seq_len = 10
    config.training.num_steps = 500
    config.training.log_every = 50
    config.training.eval_every = 100
    config.training.checkpoint_every = 100
    config.training.val_windows = 256
    return config
