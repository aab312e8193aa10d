"""POMCP: right actions in hand-built beliefs, reproducibility, tree reuse, a discrete problem (Tiger)."""

import numpy as np
import pytest

from delip_pyro.planning import POMCP, POMCPConfig
from delip_pyro.planning import _kernels as K
from delip_pyro.planning.simulator import OracleSimulator

LEFT, RIGHT, OPEN = 0, 1, 2


class Tiger:
    """The classic Tiger POMDP written against the simulator protocol (any problem plans through it).

    States 0/1 (tiger behind the left/right door); actions 0 listen, 1 open left, 2 open right.
    """

    n_actions = 3

    def reward(self, s, a):
        return np.where(a == 0, -1.0, np.where(a == s + 1, -100.0, 10.0))

    def sample_initial(self, n, rng):
        return rng.integers(2, size=n)

    def transition(self, s, a, rng):
        return np.where(a == 0, s, rng.integers(2, size=len(s)))  # opening a door resets the tiger

    def step(self, s, a, rng, observe=True):
        s2 = self.transition(s, a, rng)
        return s2, np.where(rng.random(len(s)) < 0.85, s2, 1 - s2), self.reward(s, a)

    def log_likelihood(self, s, a, s2, o, r):
        with np.errstate(divide="ignore"):
            return np.log(np.where(a == 0, np.where(o == s2, 0.85, 0.15), 0.5) * (self.reward(s, a) == r))

    def initial_log_likelihood(self, s, o):
        return np.zeros(len(s))

    def observation_key(self, o, r):
        return np.asarray(o) * 1000 + np.asarray(r).astype(int)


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


def _compiled_child_stats(planner, action, key):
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
    visits, values, size = _compiled_child_stats(planner, OPEN, key)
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
    child = planner._root.children[(OPEN, key)]
    assert planner.advance(OPEN, key)
    assert planner._root is child


def test_keys_separate_rewards_from_observations():
    sim = OracleSimulator()
    obs = np.array([[0.0, 0.0, 1.0]] * 3)
    keys = sim.observation_key(obs, np.array([1.0, 0.0, -1.0]))
    assert len(set(keys.tolist())) == 3


def test_tiger_plans_with_the_same_pomcp():
    tiger = Tiger()
    _, sure = _search(tiger, np.zeros(100, dtype=int), sims=400, max_depth=3, discount=0.95, c=110.0)
    assert sure.backend == "python"
    assert sure.action == 2  # tiger on the left: open the right door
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
    agent = POMCPAgent(Tiger(), POMCPConfig(simulations=300, max_depth=3, c=110.0), FilterConfig(n_particles=200))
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
