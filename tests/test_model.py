"""so3jax.networks, so3jax.model and so3jax.losses: shapes, the latent path, hand values."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation as ScipyRotation

from so3jax import dynamics, inertia, losses, model, networks, so3


@pytest.mark.parametrize(("image_size", "kind"), [(28, "mirror"), (28, "ray"), (32, "mirror"), (64, "mirror")])
def test_forward_shapes_and_ranges(image_size, kind):
    spec = model.ModelSpec(image_size=image_size, decoder_kind=kind)
    variables = model.init_variables(spec, key=jax.random.key(0))
    frames = jax.random.uniform(jax.random.key(1), (2, 4, image_size, image_size, 3))
    prediction, stats = model.predict_windows(spec, variables, frames, train=True)
    assert prediction.encoded_rotations.shape == (2, 4, 3, 3)
    assert prediction.reconstructions.shape == (2, 4, image_size, image_size, 3)
    assert prediction.predictions.shape == (2, 3, image_size, image_size, 3)
    assert prediction.predicted_momenta.shape == (2, 4, 3) and prediction.encoded_momenta.shape == (2, 3, 3)
    assert prediction.predictions.dtype == jnp.float32
    assert float(prediction.predictions.min()) >= 0.0 and float(prediction.predictions.max()) <= 1.0
    rotations = np.asarray(prediction.encoded_rotations, np.float64)
    np.testing.assert_allclose(
        np.swapaxes(rotations, -1, -2) @ rotations, np.broadcast_to(np.eye(3), rotations.shape), atol=2e-6
    )
    assert jax.tree.structure(stats) == jax.tree.structure(variables["batch_stats"])


def test_encoder_matches_paper_feature_size():
    assert networks.encoder_feature_size(28) == 4  # 32 * 4 * 4 = 512 features
    assert networks.encoder_feature_size(32) == 5 and networks.encoder_feature_size(64) == 13
    with pytest.raises(ValueError, match="image_size"):
        networks.encoder_feature_size(30)


def test_decoder_depends_on_the_rotation_alone():
    # The decoder's inputs are the 6 numbers of the rotation: two different images that
    # encode to the same rotation must decode to the same frame (no side channel).
    spec = model.ModelSpec()
    variables = model.init_variables(spec, key=jax.random.key(0))
    rotation = jnp.asarray(ScipyRotation.random(3, random_state=0).as_matrix(), jnp.float32)
    decoded, _ = model.decode(spec, variables, rotation, train=False)
    again, _ = model.decode(spec, variables, rotation[::-1], train=False)
    np.testing.assert_allclose(decoded[::-1], again, atol=1e-6)
    assert not np.allclose(decoded[0], decoded[1], atol=1e-4)


def test_body_frame_rays_are_the_pixels_seen_from_the_body():
    rotations = ScipyRotation.random(3, random_state=4).as_matrix()
    points, axes = networks.body_frame_rays(jnp.asarray(rotations, jnp.float32), 6)
    for n, rotation in enumerate(rotations):
        for row, column in [(0, 0), (0, 5), (2, 3), (5, 5)]:
            # Row 0 is the top of the image (world +y), column 5 its right edge (+x).
            pixel = np.array([(2 * column + 1) / 6 - 1, 1 - (2 * row + 1) / 6, 0.0])
            np.testing.assert_allclose(points[n, row, column], rotation.T @ pixel, atol=1e-6)
            np.testing.assert_allclose(axes[n, row, column], rotation.T @ [0.0, 0.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(networks.pixel_coordinates(6)[0, 5], [5 / 6, 5 / 6])


def test_the_ray_decoder_rolls_its_image_with_the_body_like_the_renderer():
    # A +90 degree roll about the view axis rotates a rendered frame by np.rot90(k=1)
    # (tests/test_datagen_render.py); the ray decoder does the same for any weights.
    decoder = networks.Decoder(kind="ray", image_size=28, ray_width=16, ray_depth=2, ray_octaves=2)
    rotations = jnp.asarray(ScipyRotation.random(4, random_state=5).as_matrix(), jnp.float32)
    roll = jnp.asarray(ScipyRotation.from_euler("z", 90, degrees=True).as_matrix(), jnp.float32)

    def latents(r):
        return jnp.concatenate([r[..., :, 0], r[..., :, 1]], axis=-1)

    variables = decoder.init(jax.random.key(0), latents(rotations), train=False)
    images = decoder.apply(variables, latents(rotations), train=False)
    rolled = decoder.apply(variables, latents(roll @ rotations), train=False)
    np.testing.assert_allclose(rolled, np.rot90(images, k=1, axes=(1, 2)), atol=1e-6)
    assert np.abs(rolled - images).max() > 1e-2  # a roll is not an invariance
    chunked = networks.Decoder(kind="ray", image_size=28, ray_width=16, ray_depth=2, ray_octaves=2, chunk_size=3)
    np.testing.assert_allclose(chunked.apply(variables, latents(rotations), train=False), images, atol=1e-6)


def test_fourier_features_are_the_octaves_of_each_input():
    x = jnp.array([[0.25, -0.5]])
    features = np.asarray(networks.fourier_features(x, 2))
    expected = [0.25, -0.5]
    expected += [np.sin(np.pi * 0.25), np.sin(-np.pi * 0.5), np.sin(2 * np.pi * 0.25), np.sin(-2 * np.pi * 0.5)]
    expected += [np.cos(np.pi * 0.25), np.cos(-np.pi * 0.5), np.cos(2 * np.pi * 0.25), np.cos(-2 * np.pi * 0.5)]
    np.testing.assert_allclose(features[0], expected, atol=1e-6)
    np.testing.assert_array_equal(networks.fourier_features(x, 0), x)


def test_the_mirror_decoder_with_input_octaves_is_the_papers_decoder_of_the_fourier_features():
    # The same weights decode (u, v) with input_octaves=3 exactly as the paper's decoder
    # decodes fourier_features((u, v), 3): the octaves change the first layer's input only.
    latents = jnp.asarray(np.random.default_rng(3).normal(size=(5, 6)), jnp.float32)
    octaves = networks.Decoder(image_size=28, input_octaves=3)
    variables = octaves.init(jax.random.key(1), latents, train=False)
    assert variables["params"]["Dense_0"]["kernel"].shape == (6 + 6 * 2 * 3, 84)
    features = networks.fourier_features(latents, 3)
    np.testing.assert_allclose(
        octaves.apply(variables, latents, train=False),
        networks.Decoder(image_size=28).apply(variables, features, train=False),
        atol=1e-6,
    )
    papers = networks.Decoder(image_size=28).init(jax.random.key(1), latents, train=False)
    assert papers["params"]["Dense_0"]["kernel"].shape == (6, 84)
    with pytest.raises(ValueError, match="input_octaves and hidden are fields of the 'mirror' decoder"):
        networks.Decoder(kind="ray", image_size=28, input_octaves=2).init(jax.random.key(1), latents, train=False)


def test_the_mirror_decoder_s_hidden_widths_set_its_dense_layers():
    latents = jnp.zeros((2, 6))
    variables = networks.Decoder(image_size=28, hidden=(32, 48)).init(jax.random.key(1), latents, train=False)
    shapes = [variables["params"][f"Dense_{i}"]["kernel"].shape for i in range(3)]
    assert shapes == [(6, 32), (32, 48), (48, 32 * 4 * 4)]
    assert networks.Decoder(image_size=28, hidden=(32, 48)).apply(variables, latents, train=False).shape == (
        2,
        28,
        28,
        3,
    )
    with pytest.raises(ValueError, match="input_octaves and hidden are fields of the 'mirror' decoder"):
        networks.Decoder(kind="ray", image_size=28, hidden=(32, 48)).init(jax.random.key(1), latents, train=False)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"decoder_input_octaves": -1}, "must be a non-negative integer"),
        ({"decoder_input_octaves": 2, "decoder_kind": "ray"}, "is a field of the 'mirror' decoder"),
        ({"decoder_hidden": (84, 0)}, "must be two positive integers"),
        ({"decoder_hidden": (84,)}, "must be two positive integers"),
        ({"decoder_hidden": 256}, "must be two positive integers"),
        ({"decoder_hidden": (256, 512), "decoder_kind": "ray"}, "is a field of the 'mirror' decoder"),
    ],
)
def test_model_spec_refuses_decoder_fields_it_cannot_use(fields, message):
    with pytest.raises(ValueError, match=message):
        model.ModelSpec(**fields)


def test_initial_state_of_true_rotations_recovers_true_momentum(x64):
    # The whole latent path without networks: true R_t and the true J give the true pi.
    inverse_inertia = jnp.array([[2.4, 0.1, 0.0], [0.1, 0.71, 0.05], [0.0, 0.05, 0.6]])
    q0 = jnp.asarray(ScipyRotation.random(random_state=2).as_quat(scalar_first=True))
    pi0 = jnp.array([20.0, -35.0, 27.0])
    truth = dynamics.rollout(q0, pi0, inverse_inertia, 1e-3, 9, solver="tsit5", rtol=1e-12, atol=1e-12)
    rotations = so3.quaternion_to_rotation(truth.q)
    start = model.initial_state(rotations[0], rotations[1], jnp.linalg.inv(inverse_inertia), 1e-3)
    # Omega changes within a frame, so log(R0^T R1)/dt is the body rate at the interval's
    # midpoint up to O(dt^2): within 3 % of pi0 here (a first-order estimate of pi0, as
    # the paper's), and within 0.1 % of the midpoint momentum.
    np.testing.assert_allclose(start.pi, pi0, rtol=0.0, atol=0.03 * 50)
    np.testing.assert_allclose(start.q, truth.q[0] * np.sign(truth.q[0][0]), atol=1e-12)
    for t in range(9):
        midpoint_pi = 0.5 * (truth.pi[t] + truth.pi[t + 1])
        estimate = model.initial_state(rotations[t], rotations[t + 1], jnp.linalg.inv(inverse_inertia), 1e-3).pi
        np.testing.assert_allclose(estimate, midpoint_pi, atol=1e-3 * 50)


def _same_rotation(q_a, q_b, atol):
    np.testing.assert_allclose(so3.quaternion_to_rotation(q_a), so3.quaternion_to_rotation(q_b), atol=atol)


@pytest.mark.parametrize(
    ("count", "inertia_tensor", "omega"),
    [
        (3, 1.3 * np.eye(3), np.array([0.4, -0.9, 0.6])),  # isotropic: every body rate stays constant
        (5, 1.3 * np.eye(3), np.array([0.4, -0.9, 0.6])),
        (5, np.diag([0.5, 1.1, 1.4]), np.array([0.0, 1.2, 0.0])),  # a spin about a principal axis
    ],
)
def test_the_k_frame_initial_state_is_exact_on_a_constant_body_rate(x64, count, inertia_tensor, omega):
    # R_j = R_0 exp(j dt hat(Omega)), a solution of Euler's equations here: the fit is the path itself.
    dt = 0.07
    start = ScipyRotation.random(random_state=count)
    path = [(start * ScipyRotation.from_rotvec(j * dt * omega)).as_matrix() for j in range(count)]
    state = model.initial_state_from_encodings(jnp.asarray(np.stack(path)), jnp.asarray(inertia_tensor), dt, substeps=8)
    _same_rotation(state.q, start.as_quat(scalar_first=True), atol=1e-10)
    np.testing.assert_allclose(state.pi, inertia_tensor @ omega, atol=1e-10)


@pytest.mark.parametrize(
    ("count", "inertia_tensor", "omega"),
    [
        (2, 1.3 * np.eye(3), np.array([0.4, -0.9, 0.6])),
        (5, 1.3 * np.eye(3), np.array([0.4, -0.9, 0.6])),
        (5, np.diag([0.5, 1.1, 1.4]), np.array([0.0, 1.2, 0.0])),
    ],
)
def test_the_initial_state_frames_before_the_first_rotation_continues_the_path_backwards(
    x64, count, inertia_tensor, omega
):
    # On a constant body rate the state m frames before R_0 is R_0 exp(-m dt hat(Omega)), pi unchanged.
    dt, before = 0.07, 4
    start = ScipyRotation.random(random_state=10 + count)
    path = [(start * ScipyRotation.from_rotvec(j * dt * omega)).as_matrix() for j in range(count)]
    state = model.initial_state_from_encodings(
        jnp.asarray(np.stack(path)), jnp.asarray(inertia_tensor), dt, substeps=8, frames_before=before
    )
    expected = start * ScipyRotation.from_rotvec(-before * dt * omega)
    _same_rotation(state.q, expected.as_quat(scalar_first=True), atol=1e-9)
    np.testing.assert_allclose(state.pi, inertia_tensor @ omega, atol=1e-10)


def test_the_k_frame_initial_state_is_the_least_squares_line_through_the_tangent_space(x64):
    # Against numpy's least squares on scipy's rotation vectors, for rotations off any
    # geodesic; J = I keeps the rate constant, so the roll back from the centre is exp(-c b).
    rng = np.random.default_rng(0)
    count, dt = 5, 0.5
    start = ScipyRotation.random(random_state=1)
    path = [start * ScipyRotation.from_rotvec(j * dt * np.array([0.3, 0.2, -0.5]) + 0.05 * rng.normal(size=3))
            for j in range(count)]  # fmt: skip
    tangent = np.stack([(path[0].inv() * r).as_rotvec() for r in path])
    design = np.stack([np.ones(count), np.arange(count)], axis=1)
    (_, slope), *_ = np.linalg.lstsq(design, tangent, rcond=None)
    centre = path[0] * ScipyRotation.from_rotvec(tangent.mean(axis=0))
    expected = centre * ScipyRotation.from_rotvec(-(count - 1) / 2 * slope)
    rotations = np.stack([r.as_matrix() for r in path])
    state = model.initial_state_from_encodings(jnp.asarray(rotations), jnp.eye(3), dt, substeps=16)
    _same_rotation(state.q, expected.as_quat(scalar_first=True), atol=1e-8)  # RK4's error
    np.testing.assert_allclose(state.pi, slope / dt, atol=1e-10)
    # Batched over leading axes, and the paper's two-frame state at k = 2.
    batched = model.initial_state_from_encodings(jnp.asarray(np.stack([rotations] * 2)), jnp.eye(3), dt, substeps=16)
    np.testing.assert_allclose(batched.pi, np.stack([state.pi] * 2), atol=1e-12)
    np.testing.assert_allclose(batched.q, np.stack([state.q] * 2), atol=1e-12)
    two = model.initial_state_from_encodings(jnp.asarray(rotations[:2]), jnp.eye(3), dt)
    paper = model.initial_state(jnp.asarray(rotations[0]), jnp.asarray(rotations[1]), jnp.eye(3), dt)
    np.testing.assert_array_equal(two.pi, paper.pi)
    np.testing.assert_array_equal(two.q, paper.q)


def test_the_k_frame_initial_state_recovers_an_euler_tops_momentum(x64):
    # A noise-free torque-free rollout of an asymmetric J (float64 Tsit5): the centred fit,
    # rolled back with J, finds pi_0 within 1 % at k = 5; the paper's two-frame state, whose
    # midpoint rate is attached to frame 0, is off by more than 2 %.
    inertia_tensor = np.diag([0.357, 1.209, 1.431])  # the prism's normalised moments, x3
    q0 = jnp.asarray(ScipyRotation.random(random_state=0).as_quat(scalar_first=True))
    pi0 = jnp.asarray(inertia_tensor @ np.array([0.075, 0.06, -0.045]))
    truth = dynamics.rollout(q0, pi0, jnp.asarray(np.linalg.inv(inertia_tensor)), 1.0, 6, solver="tsit5",
                             rtol=1e-12, atol=1e-12)  # fmt: skip
    rotations = so3.quaternion_to_rotation(truth.q)

    def error(count):
        state = model.initial_state_from_encodings(rotations[:count], jnp.asarray(inertia_tensor), 1.0, substeps=8)
        return float(jnp.linalg.norm(state.pi - pi0) / jnp.linalg.norm(pi0)), state

    assert error(2)[0] > 0.02
    relative, state = error(5)
    assert relative < 0.01
    _same_rotation(state.q, truth.q[0], atol=5e-3)


def test_the_k_frame_rate_has_the_least_squares_variance(x64):
    # Independent errors of s rad on each rotation: the rate's variance is 12 s^2 / (k (k^2 - 1) dt^2)
    # (2 s^2 / dt^2 for the paper's two frames); 4000 draws put the sample within 10 %.
    rng = np.random.default_rng(3)
    draws, noise, dt = 4000, 0.01, 1.0
    omega = np.array([0.05, 0.02, -0.04])
    for count in (2, 5):
        clean = ScipyRotation.from_rotvec(np.arange(count)[:, None] * dt * omega)
        noisy = np.stack([
            (clean * ScipyRotation.from_rotvec(noise * rng.normal(size=(count, 3)))).as_matrix() for _ in range(draws)
        ])  # fmt: skip
        rates = np.asarray(model.initial_state_from_encodings(jnp.asarray(noisy), jnp.eye(3), dt).pi)
        expected = 12 * noise**2 / (count * (count**2 - 1) * dt**2)
        np.testing.assert_allclose(rates.var(axis=0), expected, rtol=0.1)
        np.testing.assert_allclose(rates.mean(axis=0), omega, atol=4 * np.sqrt(expected / draws))


def test_the_k_frame_initial_state_drives_the_windows():
    spec = model.ModelSpec(initial_state_frames=4)
    variables = model.init_variables(spec, key=jax.random.key(0))
    frames = jax.random.uniform(jax.random.key(1), (2, 5, 28, 28, 3))
    prediction, _ = model.predict_windows(spec, variables, frames, train=False)
    inertia_tensor = inertia.spd_from_params(variables["params"]["inertia"])
    start = model.initial_state_from_encodings(prediction.encoded_rotations[:, :4], inertia_tensor, 1e-3)
    # (isotropic J at initialisation: the roll back keeps the fitted rate)
    np.testing.assert_allclose(prediction.predicted_momenta[:, 0], start.pi, rtol=1e-5, atol=1e-3)
    with pytest.raises(ValueError, match=r"windows need at least 5 frames \(0 of encoder context, 4 to condition"):
        model.predict_windows(spec, variables, frames[:, :4], train=False)
    with pytest.raises(ValueError, match="initial_state_frames=3 needs dynamics='lie_poisson'"):
        model.ModelSpec(initial_state_frames=3, dynamics="lstm")
    with pytest.raises(ValueError, match="initial_state_frames must be an integer of at least 2"):
        model.ModelSpec(initial_state_frames=1)


def test_losses_equal_hand_computed_values():
    images = jnp.zeros((1, 2, 2, 2, 3)).at[0, 1].set(0.5)
    reconstructions = jnp.zeros_like(images)
    assert float(losses.reconstruction_loss(images, reconstructions)) == pytest.approx(
        0.125
    )  # half the pixels off by 0.5
    angle = 0.3
    rotation = so3.exp(jnp.array([0.0, angle, 0.0]))
    assert float(losses.latent_rotation_loss(rotation[None], jnp.eye(3)[None])) == pytest.approx(
        4 * (1 - np.cos(angle)), rel=1e-5
    )
    assert float(losses.latent_momentum_loss(jnp.array([[1.0, 2.0, 2.0]]), jnp.zeros((1, 3)))) == pytest.approx(9.0)
    momenta = jnp.array([[[1.0, 0.0, 0.0], [0.0, 2.0, 0.0]]])  # energies 0.5 and 2.0 with J^-1 = I
    assert float(losses.energy_loss(momenta, jnp.eye(3))) == pytest.approx(np.var([0.5, 2.0]))
    terms = {
        "ae": jnp.array(1.0),
        "dyn": jnp.array(2.0),
        "latent_rotation": jnp.array(3.0),
        "latent_momentum": jnp.array(4.0),
        "energy": jnp.array(10.0),
    }
    assert float(model.total_loss(terms, losses.LossWeights())) == pytest.approx(1 + 2 + 3 + 4 + 1.0)


def test_loss_terms_vanish_for_a_perfect_model():
    # Feed the latent-space losses a prediction whose rollout equals its encodings.
    inverse_inertia = jnp.diag(jnp.array([2.4, 0.71, 0.6]))
    q0 = jnp.asarray(ScipyRotation.random(random_state=3).as_quat(scalar_first=True), jnp.float32)
    states = dynamics.rollout(q0, jnp.array([0.0, 0.0, 40.0]), inverse_inertia, 1e-3, 5)  # spin about a principal axis
    rotations = so3.quaternion_to_rotation(states.q)[None]
    momenta = model.initial_state(rotations[0, :-1], rotations[0, 1:], jnp.linalg.inv(inverse_inertia), 1e-3).pi[None]
    assert float(losses.latent_rotation_loss(rotations, rotations)) < 1e-10
    np.testing.assert_allclose(momenta[0], np.broadcast_to([0.0, 0.0, 40.0], (5, 3)), atol=1e-2)
    assert float(losses.energy_loss(momenta, inverse_inertia)) < 1e-3


def test_inertia_parameters_start_isotropic_and_are_learnable():
    spec = model.ModelSpec(initial_inertia=(1.0, 2.0, 3.0))
    variables = model.init_variables(spec, key=jax.random.key(0))
    np.testing.assert_allclose(
        inertia.spd_from_params(variables["params"]["inertia"]), np.diag([1.0, 2.0, 3.0]), rtol=1e-6
    )
    np.testing.assert_allclose(model.inverse_inertia_of(variables["params"]), np.diag([1.0, 1 / 2, 1 / 3]), rtol=1e-6)


@pytest.mark.parametrize("count, size", [(608, 80), (4864, 80), (2560, 80), (14, 3), (81, 80), (160, 80)])
def test_chunk_layout_is_as_few_chunks_as_the_size_allows_with_less_than_one_padding_image_each(count, size):
    number, each = networks.chunk_layout(count, size)
    assert number == -(-count // size) and each <= size
    assert 0 <= number * each - count < number


def test_chunk_layout_of_the_decoder_at_batch_32_by_10():
    # 32 windows decode 32 x 19 = 608 images: 8 chunks of 76, where chunks of 80 pad 32.
    assert networks.chunk_layout(608, 80) == (8, 76)


@pytest.mark.parametrize("conv_impl", ["matmul_vjp"])  # the CPU path, where chunking is on
def test_chunked_convolution_blocks_give_the_same_losses_and_gradients(conv_impl):
    # 2 windows x 4 frames: 8 encoder images and 14 decoder images, in chunks of 3 (so
    # several chunks and a zero-padded last one) against one shot, with the same params.
    frames = jax.random.uniform(jax.random.key(1), (2, 4, 28, 28, 3))
    specs = [model.ModelSpec(conv_impl=conv_impl, pool_impl="mask_vjp", conv_chunk_size=size) for size in (0, 3)]
    variables = model.init_variables(specs[0], key=jax.random.key(0))
    chunked_variables = model.init_variables(specs[1], key=jax.random.key(0))
    assert jax.tree.structure(chunked_variables) == jax.tree.structure(variables)

    def loss(params, spec):
        prediction, _ = model.predict_windows(
            spec, {"params": params, "batch_stats": variables["batch_stats"]}, frames, train=True
        )
        terms = model.loss_terms(frames, prediction)
        return terms["ae"] + terms["dyn"] + terms["latent_rotation"]

    value_and_grad = jax.jit(jax.value_and_grad(loss), static_argnums=1)
    values, grads = zip(*[value_and_grad(variables["params"], spec) for spec in specs], strict=True)
    np.testing.assert_allclose(values[1], values[0], rtol=1e-5)
    # Biases right before a batch norm have a zero gradient in exact arithmetic (rounding
    # noise ~1e-11 here), so each leaf's tolerance has a floor set by the whole gradient.
    floor = 1e-6 * max(float(np.abs(leaf).max()) for leaf in jax.tree.leaves(grads[0]))
    for chunked, whole in zip(jax.tree.leaves(grads[1]), jax.tree.leaves(grads[0]), strict=True):
        np.testing.assert_allclose(chunked, whole, rtol=1e-3, atol=max(floor, 1e-4 * float(np.abs(whole).max())))


def _predictions_after_changing_frame(spec, changed_frame):
    variables = model.init_variables(spec, key=jax.random.key(0))
    frames = jax.random.uniform(jax.random.key(1), (1, 4, 28, 28, 3))
    changed = frames.at[0, changed_frame].set(jax.random.uniform(jax.random.key(2), (28, 28, 3)))
    before, _ = model.predict_windows(spec, variables, frames, train=False)
    after, _ = model.predict_windows(spec, variables, changed, train=False)
    return np.asarray(before.predictions), np.asarray(after.predictions)


@pytest.mark.parametrize("dynamics", ["lie_poisson", "lstm", "neural_ode"])
def test_a_prediction_never_sees_the_frame_it_predicts(dynamics):
    # Frame 3 is predicted (prediction index 2) from frames 0-1 (model), 0-2 (LSTM) or 0
    # (Neural ODE): changing frame 3 must leave its prediction bit for bit unchanged.
    before, after = _predictions_after_changing_frame(model.ModelSpec(dynamics=dynamics), changed_frame=3)
    np.testing.assert_array_equal(before[0, 2], after[0, 2])


def test_the_leaky_decoder_sees_the_ground_truth_of_the_frame_it_predicts():
    spec = model.ModelSpec(unpool_with_ground_truth_indices=True)
    before, after = _predictions_after_changing_frame(spec, changed_frame=3)
    np.testing.assert_array_equal(before[0, :2], after[0, :2])  # earlier predictions: untouched
    assert np.abs(before[0, 2] - after[0, 2]).max() > 1e-3  # the leak


def test_the_leaky_decoder_is_an_explicit_mirror_only_opt_in():
    assert model.ModelSpec().unpool_with_ground_truth_indices is False
    with pytest.raises(ValueError, match="needs decoder_kind='mirror'"):
        model.ModelSpec(decoder_kind="ray", unpool_with_ground_truth_indices=True)
    with pytest.raises(ValueError, match="dynamics must be one of"):
        model.ModelSpec(dynamics="gru")


def test_pool_masks_are_one_hot_per_window_and_unpool_the_encoders_maxima():
    spec = model.ModelSpec()
    variables = model.init_variables(spec, key=jax.random.key(0))
    images = jax.random.uniform(jax.random.key(3), (3, 28, 28, 3))
    (rotations, masks), _ = model.encode(spec, variables, images, return_pool_masks=True)
    plain, _ = model.encode(spec, variables, images)
    np.testing.assert_array_equal(rotations, plain)
    assert [m.shape for m in masks] == [(3, 24, 24, 16), (3, 8, 8, 32)]
    for mask in masks:
        windows = np.asarray(mask).reshape(3, mask.shape[1] // 2, 2, mask.shape[2] // 2, 2, -1)
        np.testing.assert_array_equal(windows.sum(axis=(2, 4)), 1.0)


@pytest.mark.parametrize("with_mask", [False, True])
def test_mirror_decoder_block_is_upsample_then_elu_then_the_two_full_convolutions(with_mask):
    # The paper's order, written out with lax: the block applies its first ELU before the
    # upsampling (a quarter of the pixels), which must give the same values and gradients.
    x = jax.random.normal(jax.random.key(0), (2, 4, 4, 5))
    mask = (jax.random.uniform(jax.random.key(1), (2, 8, 8, 5)) > 0.5).astype(jnp.float32)
    inputs = (x, mask) if with_mask else x
    block = networks._MirrorDecoderBlock(features=(6, 3), conv_impl="matmul_vjp")
    params = block.init(jax.random.key(2), None, inputs)["params"]

    def reference(params, x):
        def full_conv(h, p):
            dn = ("NHWC", "HWIO", "NHWC")
            return (
                jax.lax.conv_general_dilated(h, p["kernel"], (1, 1), ((2, 2), (2, 2)), dimension_numbers=dn) + p["bias"]
            )

        h = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)
        h = jax.nn.elu(h * mask if with_mask else h)
        return full_conv(jax.nn.elu(full_conv(h, params["Conv3x3_0"])), params["Conv3x3_1"])

    def output(params, x):
        return block.apply({"params": params}, None, (x, mask) if with_mask else x)[1]

    np.testing.assert_allclose(output(params, x), reference(params, x), rtol=1e-5, atol=1e-6)
    cotangent = jax.random.normal(jax.random.key(3), (2, 12, 12, 3))
    got = jax.grad(lambda p, x: jnp.sum(output(p, x) * cotangent), argnums=(0, 1))(params, x)
    want = jax.grad(lambda p, x: jnp.sum(reference(p, x) * cotangent), argnums=(0, 1))(params, x)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5 * float(np.abs(w).max()))


def test_the_mirror_decoder_gives_the_same_images_and_gradients_with_either_conv_impl():
    # matmul_vjp runs each block's upsampling and first convolution polyphase and its ELUs
    # with the output-reading backward; xla upsamples and convolves as written. The same
    # parameter tree serves both.
    latents = jax.random.normal(jax.random.key(0), (3, 6))
    decoders = {impl: networks.Decoder(conv_impl=impl) for impl in ("xla", "matmul_vjp")}
    variables = decoders["xla"].init(jax.random.key(1), latents, train=False)
    assert jax.tree.structure(decoders["matmul_vjp"].init(jax.random.key(1), latents, train=False)) == (
        jax.tree.structure(variables)
    )
    cotangent = jax.random.normal(jax.random.key(2), (3, 28, 28, 3))

    def loss(params, impl):
        images = decoders[impl].apply({**variables, "params": params}, latents, train=False)
        return jnp.sum(images * cotangent), images

    (_, want), want_grads = jax.value_and_grad(loss, has_aux=True)(variables["params"], "xla")
    (_, got), got_grads = jax.value_and_grad(loss, has_aux=True)(variables["params"], "matmul_vjp")
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    for g, w in zip(jax.tree.leaves(got_grads), jax.tree.leaves(want_grads), strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-5 * float(np.abs(w).max()))


@pytest.mark.parametrize("dynamics", ["lstm", "neural_ode"])
def test_baselines_use_the_latent_mse_and_the_model_its_three_latent_terms(dynamics):
    frames = jax.random.uniform(jax.random.key(1), (2, 4, 28, 28, 3))
    terms = {}
    for name in ("lie_poisson", dynamics):
        spec = model.ModelSpec(dynamics=name)
        prediction, _ = model.predict_windows(
            spec, model.init_variables(spec, key=jax.random.key(0)), frames, train=True
        )
        terms[name] = {key: float(value) for key, value in model.loss_terms(frames, prediction).items()}
        assert prediction.predicted_rotations.shape == (2, 4, 3, 3)
    assert terms["lie_poisson"]["latent_vector"] == 0.0 and terms["lie_poisson"]["latent_rotation"] > 0
    assert terms[dynamics]["latent_vector"] > 0
    assert terms[dynamics]["latent_rotation"] == terms[dynamics]["latent_momentum"] == terms[dynamics]["energy"] == 0.0
    # Hand value of the baseline's latent term: MSE of the 6-vectors.
    assert float(losses.latent_vector_loss(jnp.ones((2, 6)), jnp.zeros((2, 6)))) == pytest.approx(1.0)


def _blind_to_context(spec: model.ModelSpec, one_frame: model.Variables) -> model.Variables:
    """The variables of ``spec``'s context encoder that ignore every frame but the newest.

    Its first convolution's weights on the older frames' channels are 0 and on the newest
    frame's are the one-frame encoder's; every other weight is the one-frame model's.
    """
    kernel = one_frame["params"]["encoder"]["block_0"]["Conv3x3_0"]["kernel"]
    blind = jnp.concatenate([jnp.zeros((*kernel.shape[:2], 3 * spec.context_frames, kernel.shape[3])), kernel], 2)
    params = jax.tree.map(lambda x: x, one_frame["params"])
    params["encoder"]["block_0"]["Conv3x3_0"]["kernel"] = blind
    return {"params": params, "batch_stats": one_frame["batch_stats"]}


def test_context_stacks_hold_each_frame_after_the_ones_before_it():
    frames = np.random.default_rng(0).uniform(size=(2, 6, 4, 4, 3)).astype(np.float32)
    stacks = np.asarray(model.context_stacks(jnp.asarray(frames), 3))
    assert stacks.shape == (2, 4, 4, 4, 9)
    for s in range(4):  # stack s belongs to frame s + 2 and holds frames s, s + 1, s + 2, oldest first
        np.testing.assert_array_equal(
            stacks[:, s], np.concatenate([frames[:, s], frames[:, s + 1], frames[:, s + 2]], -1)
        )
    np.testing.assert_array_equal(np.asarray(model.context_stacks(jnp.asarray(frames), 1)), frames)
    with pytest.raises(ValueError, match="6 frames are fewer than an encoder context of 7"):
        model.context_stacks(jnp.asarray(frames), 7)


def test_a_context_encoder_blind_to_its_context_is_the_one_frame_model():
    one = model.ModelSpec()
    spec = model.ModelSpec(encoder_context=3)
    one_frame = model.init_variables(one, key=jax.random.key(0))
    variables = _blind_to_context(spec, one_frame)
    assert jax.tree.structure(variables) == jax.tree.structure(model.init_variables(spec, key=jax.random.key(1)))
    windows = jax.random.uniform(jax.random.key(2), (2, 2 + 5, 28, 28, 3))
    got, _ = model.predict_windows(spec, variables, windows, train=False)
    want, _ = model.predict_windows(one, one_frame, windows[:, 2:], train=False)
    for name in ("encoded_rotations", "reconstructions", "predicted_rotations", "predictions", "predicted_momenta"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), atol=2e-5, err_msg=name)
    terms = model.loss_terms(model.predicted_frames(spec, windows), got)
    for name, value in model.loss_terms(windows[:, 2:], want).items():
        np.testing.assert_allclose(terms[name], value, rtol=1e-4, atol=1e-7, err_msg=name)


def test_a_context_encoder_reads_the_frames_before_each_frame_and_none_after():
    spec = model.ModelSpec(encoder_context=3)
    variables = model.init_variables(spec, key=jax.random.key(0))
    frames = jax.random.uniform(jax.random.key(1), (8, 28, 28, 3))
    before, _ = model.encode_sequence(spec, variables, frames)
    assert before.shape == (6, 3, 3)  # frames 2 .. 7
    after, _ = model.encode_sequence(spec, variables, frames.at[4].set(1.0 - frames[4]))
    moved = np.abs(np.asarray(after) - np.asarray(before)).max(axis=(1, 2))
    np.testing.assert_array_equal(moved[:2], 0.0)  # frames 2 and 3 come before frame 4
    assert np.all(moved[2:5] > 1e-4)  # frames 4, 5 and 6 see it
    assert moved[5] == 0.0  # frame 7's context is frames 5 .. 7
    with pytest.raises(ValueError, match="needs encoder_context=1"):
        model.ModelSpec(encoder_context=2, unpool_with_ground_truth_indices=True)
