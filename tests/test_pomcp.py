"""POMCP: right actions in hand-built beliefs, reproducibility, tree reuse, a discrete problem (Tiger),
and the generic path's waves: the sequential search at one simulation per wave, one step call per
level, and clear errors for a simulator's bad output."""

import math

import numpy as np
import pytest

from delip_pyro.planning import POMCP, POMCPConfig
from delip_pyro.planning import _kernels as K
from delip_pyro.planning.examples.tiger import Tiger
from delip_pyro.planning.simulator import OracleSimulator, SimulatorError

LEFT, RIGHT, OPEN = 0, 1, 2


def _search(sim, particles, sims=300, seed=0, **kw):
    planner = POMCP(sim, POMCPConfig(simulations=sims, **kw))
    return planner, planner.search(np.asarray(particles), None, np.random.default_rng(seed))


@pytest.mark.parametrize("backend", ["compiled", "python"])
def test_opens_at_the_goal_door(backend):
    sims = 1000 if backend == "compiled" else 150
    _, res = _search(OracleSimulator(), np.full(200, 6.1), sims=sims, backend=backend)
    assert res.action == OPEN
    assert res.values[OPEN] > res.values[LEFT] and res.values[OPEN] > res.values[RIGHT]
    assert res.visits.sum() == sims and res.backend == backend


@pytest.mark.parametrize("x, away", [(-14.5, RIGHT), (15.0, LEFT)])
@pytest.mark.parametrize("seed", [0, 1])
def test_moves_away_from_a_wall(x, away, seed):
    _, res = _search(OracleSimulator(), np.full(200, x), sims=2000, seed=seed)
    assert res.action == away
    into_wall = LEFT if away == RIGHT else RIGHT
    assert res.values[into_wall] < res.values[away]


def test_walks_towards_the_goal_from_a_known_position():
    _, res = _search(OracleSimulator(), np.full(200, 1.0), sims=2000)
    assert res.action == RIGHT


def test_same_seed_same_search_and_different_seed_differs():
    sim = OracleSimulator()
    parts = np.random.default_rng(5).normal(0, 5, 500)
    a = _search(sim, parts, sims=500, seed=3)[1]
    b = _search(sim, parts, sims=500, seed=3)[1]
    c = _search(sim, parts, sims=500, seed=4)[1]
    np.testing.assert_array_equal(a.visits, b.visits)
    np.testing.assert_array_equal(a.values, b.values)
    assert a.tree_size == b.tree_size
    assert not np.array_equal(a.values, c.values)


def _child_stats(planner, action, key):
    t = planner._tree
    child = K.find_child(t["child_head"], t["sibling"], t["key"], 0, action, key)
    assert child != K.NO_NODE
    return t["q_visits"][child].copy(), t["q_values"][child].copy(), _subtree_size(t, child)


def _subtree_size(t, node):
    size, stack = 0, [node]
    while stack:
        n = stack.pop()
        size += 1
        for a in range(t["q_visits"].shape[1]):
            c = t["child_head"][n, a]
            while c != K.NO_NODE:
                stack.append(c)
                c = t["sibling"][c]
    return size


def test_tree_reuse_keeps_the_subtree_of_the_real_action_and_key():
    sim = OracleSimulator()
    planner, res = _search(sim, np.full(200, 6.1), sims=800)
    key = int(sim.observation_key(np.array([[0.0, 0.0, 1.0]]), np.array([1.0]))[0])  # at a door, +1
    visits, values, size = _child_stats(planner, OPEN, key)
    assert planner.advance(OPEN, key)
    new_visits, new_values = planner.root_statistics()
    np.testing.assert_array_equal(new_visits, visits)
    np.testing.assert_array_equal(new_values, values)
    assert planner.tree_size == size
    res2 = planner.search(np.full(200, 6.1), None, np.random.default_rng(1))
    assert res2.reused_visits == visits.sum() and res2.visits.sum() == visits.sum() + 800
    # a key never seen (left-wall signal at the goal) gives a fresh tree
    unseen = int(sim.observation_key(np.array([[1.0, 1.0, 1.0]]), np.array([-1.0]))[0])
    assert not planner.advance(OPEN, unseen)
    assert planner.tree_size == 1 and planner.root_statistics()[0].sum() == 0


def test_tree_reuse_python_backend():
    sim = OracleSimulator()
    planner, _ = _search(sim, np.full(50, 6.1), sims=100, backend="python")
    key = int(sim.observation_key(np.array([[0.0, 0.0, 1.0]]), np.array([1.0]))[0])
    visits, values, size = _child_stats(planner, OPEN, key)
    assert planner.advance(OPEN, key)
    np.testing.assert_array_equal(planner.root_statistics()[0], visits)
    np.testing.assert_array_equal(planner.root_statistics()[1], values)
    assert planner.tree_size == size


def test_keys_separate_rewards_from_observations():
    sim = OracleSimulator()
    obs = np.array([[0.0, 0.0, 1.0]] * 3)
    keys = sim.observation_key(obs, np.array([1.0, 0.0, -1.0]))
    assert len(set(keys.tolist())) == 3


def test_tiger_plans_with_the_same_pomcp():
    tiger = Tiger()
    # tiger on the left for sure: opening the right door pays at once (at depth 3 it leads listening
    # then opening by only 0.55, less than the random rollouts' noise, so neither wins reliably)
    _, sure = _search(tiger, np.zeros(100, dtype=int), sims=400, max_depth=1, discount=0.95, c=110.0)
    assert sure.backend == "python"
    assert sure.action == 2
    _, unsure = _search(tiger, np.array([0, 1] * 50), sims=2000, max_depth=3, discount=0.95, c=110.0)
    assert unsure.action == 0  # 50/50: listen first
    with pytest.raises(ValueError, match="compiled"):
        POMCP(tiger, POMCPConfig(backend="compiled"))


def test_tiger_filter_and_agent_with_the_generic_parts():
    from delip_pyro.planning.agents import POMCPAgent
    from delip_pyro.planning.filtering import FilterConfig, ParticleFilter

    pf = ParticleFilter(Tiger(), FilterConfig(n_particles=400))
    rng = np.random.default_rng(0)
    pf.reset(0, rng)
    for _ in range(3):
        pf.update(0, 0, -1.0, rng)  # listen, hear the tiger on the left, three times
    assert pf.weights[pf.particles == 0].sum() > 0.95
    # depth 1, as above: deeper, listening once more is nearly as good and the search picks either
    agent = POMCPAgent(Tiger(), POMCPConfig(simulations=300, max_depth=1, c=110.0), FilterConfig(n_particles=200))
    agent.reset(0, np.random.default_rng(1))
    for _ in range(3):
        agent.act()
        agent.observe(0, 0, -1.0)
    assert agent.act() == 2  # sure enough now: open the right door


def test_config_and_input_validation():
    with pytest.raises(ValueError, match="simulations"):
        POMCPConfig(simulations=0)
    with pytest.raises(ValueError, match="discount"):
        POMCPConfig(discount=0.0)
    planner = POMCP(OracleSimulator(), POMCPConfig(simulations=10))
    with pytest.raises(ValueError, match="weights"):
        planner.search(np.zeros(3), np.array([1.0, np.nan, 1.0]), np.random.default_rng(0))
    with pytest.raises(ValueError, match="particle"):
        planner.search(np.zeros(0), None, np.random.default_rng(0))


# --- the generic path's waves ------------------------------------------------------------------
class _Node:
    """A node of the reference search below."""

    def __init__(self, n_actions):
        self.visits, self.children = 0, {}
        self.q_visits, self.q_values = np.zeros(n_actions, dtype=np.int64), np.zeros(n_actions)


def _sequential_search(sim, root, particles, rng, sims, max_depth, c, discount):
    """POMCP one simulation at a time with a dict tree, as the generic path ran before its waves."""
    A = sim.n_actions
    for i in rng.choice(len(particles), size=sims, p=np.full(len(particles), 1.0 / len(particles))):
        state, node, depth, tail, path = particles[i:i + 1], root, 0, 0.0, []
        while depth < max_depth:
            untried = np.flatnonzero(node.q_visits == 0)
            if len(untried):
                a = int(untried[rng.integers(len(untried))])
            else:
                a = int(np.argmax(node.q_values + c * np.sqrt(math.log(node.visits) / node.q_visits)))
            state, obs, r = sim.step(state, np.array([a]), rng, observe=True)
            r = float(r[0])
            key = sim.observation_key(obs, np.array([r]))[0].item()
            path.append((node, a, r))
            depth += 1
            child = node.children.get((a, key))
            if child is None:
                node.children[(a, key)] = _Node(A)
                g = 1.0
                for _ in range(depth, max_depth):
                    state, _o, rr = sim.step(state, rng.integers(A, size=1), rng, observe=False)
                    tail += g * float(rr[0])
                    g *= discount
                break
            node = child
        ret = tail
        for node, a, r in reversed(path):
            ret = r + discount * ret
            node.visits += 1
            node.q_visits[a] += 1
            node.q_values[a] += (ret - node.q_values[a]) / node.q_visits[a]
    return root


def _all_stats(root):
    out, stack = [], [root]
    while stack:
        n = stack.pop()
        out.append((tuple(n.q_visits.tolist()), tuple(n.q_values.tolist())))
        stack.extend(n.children.values())
    return sorted(out)


def _all_flat_stats(planner):
    t = planner._tree
    return sorted((tuple(t["q_visits"][i].tolist()), tuple(t["q_values"][i].tolist())) for i in range(t["size"]))


@pytest.mark.parametrize("problem", ["tiger", "doors"])
def test_one_simulation_per_wave_is_the_sequential_search(problem):
    if problem == "tiger":
        sim, parts, kw = Tiger(), np.array([0, 1] * 50), dict(max_depth=3, c=110.0, discount=0.95)
    else:
        sim, parts, kw = OracleSimulator(), np.random.default_rng(5).normal(0, 5, 300), dict(max_depth=30, c=3.0,
                                                                                          discount=0.95)
    planner = POMCP(sim, POMCPConfig(simulations=400, backend="python", batch_size=1, **kw))
    rng, ref_rng = np.random.default_rng(3), np.random.default_rng(3)
    res = planner.search(parts, None, rng)
    root = _sequential_search(sim, _Node(sim.n_actions), parts, ref_rng, 400, **kw)
    np.testing.assert_array_equal(res.visits, root.q_visits)
    np.testing.assert_array_equal(res.values, root.q_values)  # bit for bit
    assert _all_flat_stats(planner) == _all_stats(root)
    ref_rng.random()  # search() draws its tie-break after the simulations
    assert rng.random() == ref_rng.random()  # the same random numbers, drawn in the same order


def test_waves_spread_out_and_count_every_simulation():
    tiger = Tiger()
    planner = POMCP(tiger, POMCPConfig(simulations=3, max_depth=3, batch_size=3))
    res = planner.search(np.array([0, 1]), None, np.random.default_rng(0))
    assert res.visits.tolist() == [1, 1, 1]  # one wave: each simulation sees the others' pending visits
    planner = POMCP(tiger, POMCPConfig(simulations=1000, max_depth=3, c=110.0, batch_size=64))
    res = planner.search(np.array([0, 1]), None, np.random.default_rng(0))
    assert res.visits.sum() == 1000 and res.max_tree_depth == 3 and res.backend == "python"
    t = planner._tree
    assert (t["visits"][:t["size"]] == t["q_visits"][:t["size"]].sum(1)).all()  # no virtual visit left behind


class _Counting:
    """Tiger with its step calls recorded (the batch size of each)."""

    def __init__(self, inner=None):
        self.inner, self.calls = inner if inner is not None else Tiger(), []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def step(self, states, actions, rng, observe=True):
        self.calls.append((len(states), observe))
        return self.inner.step(states, actions, rng, observe)


@pytest.mark.parametrize("batch", [1, 50, 200])
def test_one_step_call_per_depth_level_of_a_wave(batch):
    sim = _Counting()
    planner = POMCP(sim, POMCPConfig(simulations=200, max_depth=5, c=110.0, batch_size=batch))
    planner.search(np.array([0, 1]), None, np.random.default_rng(0))
    waves = 200 // batch
    assert len(sim.calls) <= waves * 2 * 5  # per wave at most max_depth tree levels and as many rollout levels
    assert len(sim.calls) >= waves  # and at least one
    assert sum(n for n, obs in sim.calls if obs) >= 200  # every simulation takes at least one tree step
    assert max(n for n, _ in sim.calls) == batch


def test_the_compiled_path_stays_for_a_simulator_that_offers_it():
    assert POMCP(OracleSimulator(), POMCPConfig()).backend == "compiled"
    assert POMCP(OracleSimulator(), POMCPConfig(backend="python")).backend == "python"
    assert POMCP(Tiger(), POMCPConfig()).backend == "python"


class _StringKeys(_Counting):
    def observation_key(self, observations, rewards):
        return np.array(["left" if o == 0 else "right" for o in observations], dtype=object)


def test_keys_that_are_not_integers_are_numbered():
    sim = _StringKeys()
    planner = POMCP(sim, POMCPConfig(simulations=300, max_depth=3, c=110.0))
    planner.search(np.zeros(10, dtype=int), None, np.random.default_rng(0))
    visits, _, size = _child_stats(planner, 0, planner._keys.lookup("left"))
    assert planner.advance(0, "left") and planner.tree_size == size
    assert not planner.advance(0, "never heard")


class _Bad(_Counting):
    """Tiger whose step breaks in one way (``fault``)."""

    def __init__(self, fault):
        super().__init__()
        self.fault = fault

    def step(self, states, actions, rng, observe=True):
        s2, o, r = super().step(states, actions, rng, observe)
        f = self.fault
        if f == "short rewards":
            r = r[:-1]
        elif f == "2-d rewards":
            r = r[:, None]
        elif f == "nan reward":
            r = r.copy()
            r[0] = np.nan
        elif f == "inf rollout reward" and not observe:
            r = np.full(len(r), np.inf)
        elif f == "short states":
            s2 = s2[:-1]
        elif f == "reshaped states":
            s2 = s2[:, None]
        elif f == "no observations" and observe:
            o = None
        elif f == "short observations" and observe:
            o = o[:-1]
        elif f == "pair":
            return s2, r
        return s2, o, r


@pytest.mark.parametrize("fault, message", [
    ("short rewards", r"rewards of shape \(63,\) for 64 states"),
    ("2-d rewards", r"rewards of shape \(64, 1\) for 64 states"),
    ("nan reward", r"non-finite reward \(nan\)"),
    ("inf rollout reward", r"non-finite reward \(inf\)"),
    ("short states", r"next states of shape \(63,\) for states of shape \(64,\)"),
    ("reshaped states", r"next states of shape \(64, 1\)"),
    ("no observations", r"observations of None for 64 states"),
    ("short observations", r"observations of shape \(63,\) for 64 states"),
    ("pair", r"must return \(next_states, observations, rewards\)"),
])
def test_a_bad_step_is_one_clear_error_on_the_first_wave(fault, message):
    sim = _Bad(fault)
    planner = POMCP(sim, POMCPConfig(simulations=640, max_depth=3, batch_size=64))
    with pytest.raises(SimulatorError, match=r"^_Bad\.step .*" + message):
        planner.search(np.array([0, 1]), None, np.random.default_rng(0))
    assert sum(1 for n, _ in sim.calls if n == 64 and _) == 1  # raised within the first wave: one tree step so far
    assert isinstance(SimulatorError("x"), ValueError)


class _BadKeys(_Counting):
    def observation_key(self, observations, rewards):
        return np.stack([observations, observations], axis=1)


def test_bad_keys_are_one_clear_error():
    planner = POMCP(_BadKeys(), POMCPConfig(simulations=64, max_depth=3, batch_size=64))
    with pytest.raises(SimulatorError, match=r"^_BadKeys\.observation_key returned keys of shape \(64, 2\)"):
        planner.search(np.array([0, 1]), None, np.random.default_rng(0))


def test_batch_size_is_validated_and_defaults_to_16_waves():
    with pytest.raises(ValueError, match="batch_size"):
        POMCPConfig(batch_size=0)
    assert POMCPConfig().wave_size == 125 and POMCPConfig(simulations=300).wave_size == 18
    assert POMCPConfig(simulations=10).wave_size == 1 and POMCPConfig(batch_size=7).wave_size == 7
    sim = _Counting()
    POMCP(sim, POMCPConfig(simulations=160, max_depth=1)).search(np.array([0, 1]), None, np.random.default_rng(0))
    assert [n for n, _ in sim.calls] == [10] * 16  # depth 1: one step per wave, no rollout


def test_a_learned_simulator_calling_its_networks_plans_through_the_waves():
    from delip_pyro.planning.learned_simulator import LearnedSimulator, LearnedSimulatorConfig
    from delip_pyro.testing import DoorsReferenceModel

    sim = LearnedSimulator(DoorsReferenceModel(), LearnedSimulatorConfig(tabulate=False))
    planner, res = _search(sim, np.full((100, 1), 6.1), sims=256, max_depth=8)  # latents [n, 1]
    assert res.backend == "python" and res.visits.sum() == 256
    assert res.action == OPEN
