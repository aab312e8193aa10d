"""Compiled POMCP search over a tree stored as flat arrays with integer node ids (numba, one thread).

A node is a history ending in an observation key. Per node ``n``: ``visits[n]``, ``key[n]``,
``sibling[n]`` (next child of the same parent action); per node and action: ``q_visits[n, a]``,
``q_values[n, a]`` and ``child_head[n, a]`` (first child, ``-1`` for none). Children of one action
are few (the keys seen after it), so a linked list beats a hash map. Node 0 is the root.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

NO_NODE = -1
TABLE = 4096  # UCB1 terms sqrt(log N) and 1/sqrt(n) are looked up below this count
SQRT_LOG = np.sqrt(np.log(np.maximum(np.arange(TABLE), 1.0)))
INV_SQRT = 1.0 / np.sqrt(np.maximum(np.arange(TABLE), 1.0))


def new_tree(capacity: int, n_actions: int) -> dict:
    """Empty tree arrays with room for ``capacity`` nodes; node 0 is a fresh root."""
    tree = {
        "visits": np.zeros(capacity, dtype=np.int64),
        "key": np.full(capacity, -1, dtype=np.int64),
        "sibling": np.full(capacity, NO_NODE, dtype=np.int64),
        "q_visits": np.zeros((capacity, n_actions), dtype=np.int64),
        "q_values": np.zeros((capacity, n_actions), dtype=np.float64),
        "child_head": np.full((capacity, n_actions), NO_NODE, dtype=np.int64),
        "size": 1,
    }
    return tree


def grow_tree(tree: dict, capacity: int) -> dict:
    """A copy of ``tree`` with room for ``capacity`` nodes."""
    old = tree["visits"].shape[0]
    if capacity <= old:
        return tree
    out = new_tree(capacity, tree["q_visits"].shape[1])
    for name in ("visits", "key", "sibling", "q_visits", "q_values", "child_head"):
        out[name][:old] = tree[name]
    out["size"] = tree["size"]
    return out


@nb.njit(cache=True, inline="always")
def find_child(child_head, sibling, key, node, action, k):
    c = child_head[node, action]
    while c != NO_NODE:
        if key[c] == k:
            return c
        c = sibling[c]
    return NO_NODE


@nb.njit(cache=True, inline="always")
def _ucb_action(visits, q_visits, q_values, node, c, n_actions, rng):
    """UCB1 over the actions of ``node``; an untried action (chosen at random among them) comes first."""
    untried = 0
    for a in range(n_actions):
        if q_visits[node, a] == 0:
            untried += 1
    if untried > 0:
        pick = int(rng.random() * untried)
        for a in range(n_actions):
            if q_visits[node, a] == 0:
                if pick == 0:
                    return a
                pick -= 1
    nv = visits[node]
    sl = c * (SQRT_LOG[nv] if nv < TABLE else math.sqrt(math.log(nv)))
    best = 0
    best_v = -np.inf
    for a in range(n_actions):
        na = q_visits[node, a]
        v = q_values[node, a] + sl * (INV_SQRT[na] if na < TABLE else 1.0 / math.sqrt(na))
        if v > best_v:
            best_v = v
            best = a
    return best


@nb.njit(cache=False)  # takes the simulator's step as an argument: numba cannot cache that
def search(step, params, particles, cdf, visits, key, sibling, q_visits, q_values, child_head,
           size, n_sims, max_depth, c, discount, n_actions, rng):
    """Run ``n_sims`` POMCP simulations from root 0; return ``(tree size, deepest tree depth)``.

    ``particles [n, D]`` with cumulative weights ``cdf [n]`` are the root belief; each simulation
    walks the tree by UCB1, adds one node where it leaves the tree and estimates it by a uniform
    random rollout to ``max_depth`` (tree depth included), then backs the discounted return up.
    """
    d_state = particles.shape[1]
    s = np.empty(d_state)
    s_next = np.empty(d_state)
    path_nodes = np.empty(max_depth, dtype=np.int64)
    path_actions = np.empty(max_depth, dtype=np.int64)
    path_rewards = np.empty(max_depth)
    deepest = 0
    total = cdf[-1]
    for _ in range(n_sims):
        i = np.searchsorted(cdf, rng.random() * total, side="right")
        if i >= particles.shape[0]:
            i = particles.shape[0] - 1
        for j in range(d_state):
            s[j] = particles[i, j]
        node = 0
        depth = 0
        tail = 0.0
        while depth < max_depth:
            a = _ucb_action(visits, q_visits, q_values, node, c, n_actions, rng)
            k, r = step(params, s, a, s_next, True, rng)
            path_nodes[depth] = node
            path_actions[depth] = a
            path_rewards[depth] = r
            depth += 1
            for j in range(d_state):  # a copy, not a swap: swapping arrays costs refcounting
                s[j] = s_next[j]
            child = find_child(child_head, sibling, key, node, a, k)
            if child == NO_NODE:
                child = size
                size += 1
                key[child] = k
                sibling[child] = child_head[node, a]
                child_head[node, a] = child
                g = 1.0
                for _d in range(depth, max_depth):
                    ra = min(int(rng.random() * n_actions), n_actions - 1)
                    _k, rr = step(params, s, ra, s_next, False, rng)
                    for j in range(d_state):
                        s[j] = s_next[j]
                    tail += g * rr
                    g *= discount
                break
            node = child
        if depth > deepest:
            deepest = depth
        ret = tail
        for t in range(depth - 1, -1, -1):
            ret = path_rewards[t] + discount * ret
            n = path_nodes[t]
            a = path_actions[t]
            visits[n] += 1
            q_visits[n, a] += 1
            q_values[n, a] += (ret - q_values[n, a]) / q_visits[n, a]
    return size, deepest


@nb.njit(cache=True)
def extract_subtree(visits, key, sibling, q_visits, q_values, child_head, new_root,
                    o_visits, o_key, o_sibling, o_q_visits, o_q_values, o_child_head):
    """Copy the subtree under ``new_root`` into the ``o_*`` arrays with it as node 0; return its size."""
    n_actions = q_visits.shape[1]
    queue = np.empty(visits.shape[0], dtype=np.int64)  # old ids in new-id order
    queue[0] = new_root
    size = 1
    head = 0
    while head < size:
        old = queue[head]
        new = head
        head += 1
        o_visits[new] = visits[old]
        o_key[new] = key[old]
        for a in range(n_actions):
            o_q_visits[new, a] = q_visits[old, a]
            o_q_values[new, a] = q_values[old, a]
            prev_new = NO_NODE
            ch = child_head[old, a]
            o_child_head[new, a] = NO_NODE
            while ch != NO_NODE:
                queue[size] = ch
                if prev_new == NO_NODE:
                    o_child_head[new, a] = size
                else:
                    o_sibling[prev_new] = size
                o_sibling[size] = NO_NODE
                prev_new = size
                size += 1
                ch = sibling[ch]
    o_sibling[0] = NO_NODE
    o_key[0] = -1
    return size


# --- the generic path: waves of simulations, the simulator called from Python once per depth level ---
# A wave's simulations descend together; each one that picks an action at a node adds a virtual visit
# there (``vl_visits[n]``, ``vl_q[n, a]``) until its backup, so the next one of the same wave sees that
# action as tried and UCB1 spreads them out. The random draws stay in Python (numba's unboxing of a
# Generator costs more than a whole level of small kernels): ``wave_expand`` counts the untried actions
# each simulation will meet, Python draws ``rng.integers(counts)``, and ``wave_select`` applies them.
# With one simulation per wave nothing is ever pending, and the search is the sequential one: the same
# UCB1 arithmetic and the same random numbers in the same order.
@nb.njit(cache=True, inline="always")
def _untried(q_visits, vl_q, node, n_actions):
    u = 0
    for a in range(n_actions):
        if q_visits[node, a] + vl_q[node, a] == 0:
            u += 1
    return u


@nb.njit(cache=True)
def wave_untried(q_visits, vl_q, seen, nodes, untried, n_actions):
    """``untried[i]``: how many untried actions the ``i``-th simulation meets at ``nodes[i]``, the ones that
    simulations before it at the same node take first counted out (an untried action is always taken)."""
    for i in range(nodes.shape[0]):
        n = nodes[i]
        untried[i] = max(0, _untried(q_visits, vl_q, n, n_actions) - seen[n])
        seen[n] += 1
    for i in range(nodes.shape[0]):
        seen[nodes[i]] = 0


@nb.njit(cache=True)
def wave_select(visits, q_visits, q_values, vl_visits, vl_q, nodes, picks, actions, c, n_actions):
    """Actions ``actions [m]`` for the simulations at ``nodes [m]``, each adding its virtual visit.

    ``picks[i] >= 0`` takes the ``picks[i]``-th untried action (in action order); ``-1`` takes UCB1's,
    pending visits counted.
    """
    for i in range(nodes.shape[0]):
        n = nodes[i]
        best = 0
        if picks[i] >= 0:
            pick = picks[i]
            for a in range(n_actions):
                if q_visits[n, a] + vl_q[n, a] == 0:
                    if pick == 0:
                        best = a
                        break
                    pick -= 1
        else:
            log_n = math.log(visits[n] + vl_visits[n])
            best_v = -np.inf
            for a in range(n_actions):
                v = q_values[n, a] + c * math.sqrt(log_n / (q_visits[n, a] + vl_q[n, a]))
                if v > best_v:
                    best_v = v
                    best = a
        vl_visits[n] += 1
        vl_q[n, best] += 1
        actions[i] = best


@nb.njit(cache=True)
def wave_expand(key, sibling, q_visits, child_head, vl_q, seen, size, slots, nodes, actions, rewards, keys,
                depth, max_depth, path_nodes, path_actions, path_rewards, path_len, status, untried, n_actions):
    """One depth level of a wave after the simulator's step: follow or add the child of every simulation.

    Simulation ``slots[i]`` took ``actions[i]`` at ``nodes[i]`` and got ``rewards[i]`` and ``keys[i]``;
    the step is recorded at ``depth`` of its path. ``status[i]`` becomes 0 when it goes on down (its
    node updated in place, ``untried[i]`` set as by :func:`wave_untried`), 1 when it added a node (its
    rollout comes next) and 2 when it reached ``max_depth`` inside the tree. Returns the tree size and
    the number going on.
    """
    going = 0
    for i in range(slots.shape[0]):
        s = slots[i]
        n = nodes[i]
        a = actions[i]
        path_nodes[s, depth] = n
        path_actions[s, depth] = a
        path_rewards[s, depth] = rewards[i]
        path_len[s] = depth + 1
        child = find_child(child_head, sibling, key, n, a, keys[i])
        if child == NO_NODE:
            child = size
            size += 1
            key[child] = keys[i]
            sibling[child] = child_head[n, a]
            child_head[n, a] = child
            status[i] = 1
        elif depth + 1 >= max_depth:
            status[i] = 2
        else:
            status[i] = 0
            nodes[i] = child
            untried[i] = max(0, _untried(q_visits, vl_q, child, n_actions) - seen[child])
            seen[child] += 1
            going += 1
    for i in range(slots.shape[0]):
        if status[i] == 0:
            seen[nodes[i]] = 0
    return size, going


@nb.njit(cache=True)
def wave_backup(visits, q_visits, q_values, vl_visits, vl_q, path_nodes, path_actions, path_rewards, path_len,
                tails, m, discount):
    """Back the discounted returns of a wave's ``m`` simulations up their paths, in order, and take their
    virtual visits back; returns the deepest path."""
    deepest = 0
    for s in range(m):
        ret = tails[s]
        depth = path_len[s]
        for t in range(depth - 1, -1, -1):
            ret = path_rewards[s, t] + discount * ret
            n = path_nodes[s, t]
            a = path_actions[s, t]
            visits[n] += 1
            q_visits[n, a] += 1
            q_values[n, a] += (ret - q_values[n, a]) / q_visits[n, a]
            vl_visits[n] -= 1
            vl_q[n, a] -= 1
        if depth > deepest:
            deepest = depth
    return deepest
