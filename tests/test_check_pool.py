"""Exact checks over worker processes give the verdicts of the checks in this process."""

import os
import time

import numpy as np
import pytest

from viik.collision import CollisionChecker
from viik.inference.check_pool import MIN_POOL_BATCH, CheckPool
from viik.robot import PANDA
from viik.scenes import load_scene


def test_pool_verdicts_equal_inline_ones():
    scene = load_scene("env-5")
    q = PANDA.sample_configurations(2 * MIN_POOL_BATCH + 7, 11)
    reference = CollisionChecker(scene, robot=PANDA).check(q)
    pool = CheckPool(processes=2)
    try:
        self_hit, env_hit = pool.check(q, scene, env=True, robot=PANDA)
        again_self, none = pool.check(q, None, env=False, robot=PANDA)          # a second scene in the same workers
    finally:
        pool.close()
    np.testing.assert_array_equal(self_hit, reference.self_collision)
    np.testing.assert_array_equal(env_hit, reference.env_collision)
    np.testing.assert_array_equal(again_self, reference.self_collision)
    assert none is None and 0 < env_hit.sum() < len(q) and self_hit.any()


def test_free_masks_and_uniform_batches_from_the_workers_equal_inline_ones():
    """The free-mask task and map mode's uniform task (drawn, checked and scored in the
    workers) against this process: every returned solution is exact, free by the full checks,
    scored as the field scorer scores it here, and the free share is neither 0 nor 1."""
    from viik.collision.sdf import scene_distance
    from viik.training.field_data import FIELD_BOX
    from viik.vision.env_score import FieldScorer
    from viik.vision.scene_field import GridSpec, grid_points

    scene = load_scene("env-5")
    checker = CollisionChecker(scene, robot=PANDA)
    spec = GridSpec.over_box(*FIELD_BOX, 0.05)
    grid = np.clip(scene_distance(scene, grid_points(spec)), -0.15, 0.15).reshape(spec.shape).astype(np.float32)
    scorer = FieldScorer(grid, spec, 0.02, PANDA.sphere_model(scoring=True), 0.15, PANDA.env_links, PANDA.arm_links)
    q = PANDA.sample_configurations(2 * MIN_POOL_BATCH + 7, 12)
    labels = checker.check(q)
    from viik.collision import free_configurations

    T = PANDA.tcp_transform(free_configurations(scene, 1, 5, robot=PANDA))[0]
    pool = CheckPool(processes=2)
    try:
        free = pool.submit_free(q, scene, env=True, robot=PANDA).result()
        batch = pool.submit_uniform(T, 600, scene, PANDA, seed=3, scorer=scorer).result()
    finally:
        pool.close()
    np.testing.assert_array_equal(free, ~labels.self_collision & ~labels.env_collision)
    assert batch.checked == 600 and 0 < len(batch.q) < 600
    again = checker.check(batch.q)
    assert not again.self_collision.any() and not again.env_collision.any()
    assert np.abs(PANDA.tcp_transform(batch.q) - T).max() < 1e-6 and batch.position_error_m.max() < 1e-6
    env, arm = scorer.scores(PANDA.frames(batch.q)[:, :len(PANDA.link_names)])
    # the links rigid with the TCP are read once per batch: equal to the solutions' pose error
    np.testing.assert_allclose(batch.env_score, env, atol=1e-6)
    np.testing.assert_allclose(batch.arm_env_score, arm, atol=1e-6)


def test_a_scorer_crosses_to_the_workers_once_and_a_worker_without_it_gets_it_again():
    """After its first tasks a scorer travels as its token; a worker that never kept it (here:
    the pool restarted, its workers fresh) answers None and the part is resent in full, so
    every batch is scored, the same as the first."""
    from viik.collision.sdf import scene_distance
    from viik.training.field_data import FIELD_BOX
    from viik.vision.env_score import FieldScorer
    from viik.vision.scene_field import GridSpec, grid_points

    scene = load_scene("env-1")
    spec = GridSpec.over_box(*FIELD_BOX, 0.05)
    grid = np.clip(scene_distance(scene, grid_points(spec)), -0.15, 0.15).reshape(spec.shape).astype(np.float32)
    scorer = FieldScorer(grid, spec, 0.02, PANDA.sphere_model(scoring=True), 0.15, PANDA.env_links, PANDA.arm_links,
                         token="test:1")
    from viik.collision import free_configurations

    T = PANDA.tcp_transform(free_configurations(scene, 1, 8, robot=PANDA))[0]
    pool = CheckPool(processes=2)
    try:
        first = pool.submit_uniform(T, 400, scene, PANDA, seed=5, scorer=scorer).result()
        pool.submit_uniform(T, 400, scene, PANDA, seed=6, scorer=scorer).result()
        assert pool._scorer_arg(scorer) == "test:1"              # sent in full twice per worker already
        by_token = pool.submit_uniform(T, 400, scene, PANDA, seed=5, scorer=scorer).result()
        pool.close()                                              # fresh workers: none keeps it
        again = pool.submit_uniform(T, 400, scene, PANDA, seed=5, scorer=scorer).result()
        np.testing.assert_array_equal(by_token.env_score, first.env_score)
    finally:
        pool.close()
    np.testing.assert_array_equal(again.q, first.q)
    np.testing.assert_array_equal(again.env_score, first.env_score)
    assert first.env_score is not None and len(first.q) > 0


def test_a_large_scene_crosses_to_the_workers_once_and_a_worker_without_it_gets_it_again():
    """A scene whose JSON is over SCENE_JSON_ONCE_BYTES (a mesh) goes with its first tasks only;
    after that a task carries its key, and a worker without its checker (fresh workers) answers
    None and gets the part again with the JSON: every kind of task gives the verdicts of the
    checks in this process."""
    import trimesh

    from viik.collision import free_configurations
    from viik.inference.check_pool import SCENE_JSON_ONCE_BYTES
    from viik.inference.prepared_scene import PreparedScene
    from viik.scenes import Scene

    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.15)
    scene = Scene(obstacles=load_scene("env-1").model_dump(mode="json")["obstacles"] + [
        {"type": "mesh", "vertices": ball.vertices.tolist(), "faces": ball.faces.tolist(), "position": [0.4, 0.0, 0.4]}])
    prepared = PreparedScene.of(scene)
    assert len(prepared.json) > SCENE_JSON_ONCE_BYTES
    checker = CollisionChecker(scene, robot=PANDA)
    q = PANDA.sample_configurations(2 * MIN_POOL_BATCH + 5, 3)
    reference = checker.check(q)
    T = PANDA.tcp_transform(free_configurations(scene, 1, 4, robot=PANDA))[0]
    pool = CheckPool(processes=2)
    try:
        for _ in range(2 * pool.processes):
            np.testing.assert_array_equal(pool.submit_free(q, prepared, env=True, robot=PANDA).result(),
                                          ~reference.self_collision & ~reference.env_collision)
        assert pool._scene_args(prepared)[1] is None                # the workers have it: the key alone
        for restart in (False, True):
            if restart:
                pool.close()                                         # fresh workers: none has the checker
            self_hit, env_hit = pool.submit(q, prepared, env=True, robot=PANDA).result()
            np.testing.assert_array_equal(env_hit, reference.env_collision)
            np.testing.assert_array_equal(self_hit, reference.self_collision)
            if restart:
                pool.close()
            free = pool.submit_free(q, prepared, env=True, robot=PANDA).result()
            np.testing.assert_array_equal(free, ~reference.self_collision & ~reference.env_collision)
            if restart:
                pool.close()
            batch = pool.submit_uniform(T, 300, prepared, PANDA, seed=2).result()
            assert len(batch.q) > 0 and checker.free(batch.q).all()
    finally:
        pool.close()
    assert 0 < reference.env_collision.sum() < len(q)


def test_cell_draws_report_per_cell_counts_from_the_workers_as_inline():
    """Map mode's cell draws come back with per-cell counts of draws checked and found free
    (what the posterior learns from): they add up to the batch, agree with each returned
    solution's own cell, and equal what this process counts for the same seed."""
    from viik.collision import free_configurations
    from viik.ik.analytic_ik import feasible_q7, sweep_cells
    from viik.inference.uniform_draws import uniform_batch

    scene = load_scene("env-5")
    T = PANDA.tcp_transform(free_configurations(scene, 1, 5, robot=PANDA))[0]
    first, last, branch = sweep_cells(T)
    cells = (first, last, branch, (last - first + 1).astype(float))
    inline = uniform_batch(CollisionChecker(scene, robot=PANDA), PANDA, T, 300, 3, 0.0, None, cells)
    pool = CheckPool(processes=2)
    try:
        batch = pool.submit_uniform(T, 600, scene, PANDA, seed=3, cells=cells).result()
    finally:
        pool.close()
    for b, m in ((inline, 300), (batch, 600)):
        assert b.cell_checked.shape == b.cell_free.shape == first.shape
        assert b.cell_checked.sum() == b.checked == m and b.cell_free.sum() == len(b.q)
        assert (b.cell_free <= b.cell_checked).all() and 0 < len(b.q) < m
    # each free solution's own cell: its branch's closed form at its q7, q7 within the cell's sweep points
    q7, solutions, _ = feasible_q7(T)
    step = q7[1] - q7[0]
    k = np.round((inline.q[:, 6] - q7[0]) / step).astype(int)
    owner = [np.flatnonzero((first <= kk) & (kk <= last) & (np.abs(solutions[kk, branch] - q).sum(-1) < 0.05))
             for kk, q in zip(k, inline.q)]
    assert all(len(o) == 1 for o in owner)
    np.testing.assert_array_equal(np.bincount([o[0] for o in owner], minlength=len(first)), inline.cell_free)
    # the first worker's part (300 draws, seed 3) is the inline batch: same solutions, and its
    # counts are part of the whole batch's
    np.testing.assert_array_equal(batch.q[:len(inline.q)], inline.q)
    assert (batch.cell_checked >= inline.cell_checked).all() and (batch.cell_free >= inline.cell_free).all()


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs CPU affinity and two CPUs")
def test_pinned_workers_each_run_on_their_own_cpu():
    """With ``pin``, each worker's affinity is one CPU of this process's set, a different one
    per worker; without, the workers keep the whole set."""
    from viik.inference.check_worker import _worker_affinity

    allowed = sorted(os.sched_getaffinity(0))
    for pin in (True, False):
        pool = CheckPool(processes=2, pin=pin)
        try:
            seen = dict(pool.run_on_each(_worker_affinity))
        finally:
            pool.close()
        assert len(seen) == 2, "both workers answered"
        if pin:
            cpus = [tuple(c) for c in seen.values()]
            assert all(len(c) == 1 and c[0] in allowed for c in cpus) and len(set(cpus)) == 2, seen
        else:
            assert all(c == allowed for c in seen.values()), seen


def test_pinned_parts_go_to_the_worker_on_this_cpu_last(monkeypatch):
    """With pinned workers, the part for the worker pinned to the sending thread's CPU is sent
    after the others (a pipe write lets its reader take the writer's CPU at once), and the
    results still come back in part order; unpinned, parts go out in order."""
    import viik.inference.check_pool as check_pool
    import viik.inference.worker_process as worker_process
    from viik.inference.check_worker import _current_cpu, _worker_affinity

    if hasattr(os, "sched_getaffinity") and len(os.sched_getaffinity(0)) < 2:
        pytest.skip("pinning two workers to different CPUs needs two")
    assert _current_cpu() in os.sched_getaffinity(0), "sched_getcpu reads this thread's CPU"
    for pin in (True, False):
        pool = CheckPool(processes=2, pin=pin)
        try:
            workers = pool._pool()
            sent = []
            original = worker_process.WorkerProcess._send

            def recording(self, task, original=original, sent=sent, workers=workers):
                sent.append(workers.index(self))
                return original(self, task)
            monkeypatch.setattr(worker_process.WorkerProcess, "_send", recording)
            for here in (0, 1):
                sent.clear()
                # The thread's CPU, as the pool sees it: that of worker `here` when pinned.
                monkeypatch.setattr(check_pool, "_current_cpu", lambda here=here, workers=workers, pin=pin:
                                    workers[here].cpu if pin else 0)
                answers = pool.run_on_each(_worker_affinity)
                assert [pid for pid, _ in answers] == [w.proc.pid for w in workers], "results in part order"
                assert sent == ([1 - here, here] if pin else [0, 1]), (pin, here, sent)
        finally:
            monkeypatch.undo()
            pool.close()


def test_many_tasks_in_flight_from_many_threads_each_get_their_own_answer():
    """Threads that each start several batches before waiting for any (map mode's batched
    first chunks do) get each batch's own verdicts, equal to this process's, with no deadlock."""
    import threading

    scene = load_scene("env-5")
    checker = CollisionChecker(scene, robot=PANDA)
    batches = [PANDA.sample_configurations(MIN_POOL_BATCH + 40 * i, 100 + i) for i in range(12)]
    reference = [checker.free(q) for q in batches]
    pool = CheckPool(processes=2)
    got, errors = {}, []

    def client(first: int) -> None:
        try:
            pending = [(i, pool.submit_free(batches[i], scene, env=True, robot=PANDA)) for i in range(first, first + 3)]
            for i, p in reversed(pending):          # collected in another order than started
                got[i] = p.result()
        except Exception as exc:   # noqa: BLE001 - reported below
            errors.append(exc)

    try:
        threads = [threading.Thread(target=client, args=(3 * t,)) for t in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert not any(t.is_alive() for t in threads), "a client never got its answers"
    finally:
        pool.close()
    assert not errors, errors
    for i, want in enumerate(reference):
        np.testing.assert_array_equal(got[i], want)


def test_a_dead_worker_is_replaced_and_an_error_in_a_worker_is_raised_here():
    """A worker killed between tasks is started again and the next task answers correctly;
    an exception in a worker is raised in the caller; a task that kills its worker every
    time is given up with an error that says so, and the pool goes on working."""
    import signal

    from viik.inference.check_worker import _worker_affinity

    scene = load_scene("env-1")
    q = PANDA.sample_configurations(2 * MIN_POOL_BATCH, 3)
    want = CollisionChecker(scene, robot=PANDA).free(q)
    pool = CheckPool(processes=2)
    try:
        before = [pid for pid, _ in pool.run_on_each(_worker_affinity)]
        os.kill(before[0], signal.SIGKILL)
        np.testing.assert_array_equal(pool.submit_free(q, scene, env=True, robot=PANDA).result(), want)
        after = [pid for pid, _ in pool.run_on_each(_worker_affinity)]
        assert after[0] != before[0] and after[1] == before[1]
        with pytest.raises(ZeroDivisionError):
            pool.run_on_each(divmod, 1, 0)
        with pytest.raises(RuntimeError, match="died on this task"):
            pool.run_on_each(os._exit, 3)
        np.testing.assert_array_equal(pool.submit_free(q, scene, env=True, robot=PANDA).result(), want)
    finally:
        pool.close()


def test_staged_checks_stop_at_the_need():
    """With ``want`` the draws and checks stop once that many are free (every one exact and
    free, the per-cell counts those of what was checked, stages after the first where it fell
    short); over the workers each part checks to its share of ``want``."""
    from viik.collision import free_configurations
    from viik.ik.analytic_ik import sweep_cells
    from viik.inference.uniform_draws import uniform_batch

    scene = load_scene("env-5")
    checker = CollisionChecker(scene, robot=PANDA)
    for T in PANDA.tcp_transform(free_configurations(scene, 30, 5, robot=PANDA)):   # a target 30-80 % free
        first, last, branch = sweep_cells(T)
        cells = (first, last, branch, (last - first + 1).astype(float))
        full = uniform_batch(checker, PANDA, T, 800, 3, 0.0, None, cells)
        rate = len(full.q) / full.checked
        if 0.3 < rate < 0.8:
            break
    assert 0.3 < rate < 0.8 and full.checked == 800
    want = int(0.4 * len(full.q))
    staged = uniform_batch(checker, PANDA, T, 800, 3, 0.0, None, cells, want=want)
    assert want <= len(staged.q) and staged.checked < full.checked
    assert staged.checked > int(1.1 * want) + 8, "the first stage fell short: later stages drew the rest"
    assert staged.cell_checked.sum() == staged.checked and staged.cell_free.sum() == len(staged.q)
    labels = checker.check(staged.q)
    assert not labels.self_collision.any() and not labels.env_collision.any()
    assert np.abs(PANDA.tcp_transform(staged.q) - T).max() < 1e-6
    short = uniform_batch(checker, PANDA, T, 100, 3, 0.0, None, cells, want=10 * len(full.q))
    assert short.checked == 100, "a need the draws cannot meet checks every draw"
    pool = CheckPool(processes=2)
    try:
        parts = pool.submit_uniform(T, 800, scene, PANDA, seed=3, cells=cells, want=want).result()
    finally:
        pool.close()
    assert want <= len(parts.q) and parts.checked < 800
    labels = checker.check(parts.q)
    assert not labels.self_collision.any() and not labels.env_collision.any()


def test_many_targets_in_one_task_per_worker_equal_their_batches_one_by_one():
    """submit_uniform_many: several targets' closed-form pools (cells or none, a need or none),
    dealt to the workers whole, come back in job order, each the batch this process draws and
    checks with the same seed alone; so do they with every stage of all the jobs checked in one
    call (uniform_batches), and again from fresh workers that must be sent the scorer."""
    from viik.collision import free_configurations
    from viik.collision.sdf import scene_distance
    from viik.ik.analytic_ik import sweep_cells
    from viik.inference.uniform_draws import uniform_batch, uniform_batches
    from viik.training.field_data import FIELD_BOX
    from viik.vision.env_score import FieldScorer
    from viik.vision.scene_field import GridSpec, grid_points

    scene = load_scene("env-1")
    checker = CollisionChecker(scene, robot=PANDA)
    spec = GridSpec.over_box(*FIELD_BOX, 0.05)
    grid = np.clip(scene_distance(scene, grid_points(spec)), -0.15, 0.15).reshape(spec.shape).astype(np.float32)
    scorer = FieldScorer(grid, spec, 0.02, PANDA.sphere_model(scoring=True), 0.15, PANDA.env_links, PANDA.arm_links,
                         token="test:many")
    targets = PANDA.tcp_transform(free_configurations(scene, 5, 9, robot=PANDA))
    jobs = []
    for j, T in enumerate(targets):
        first, last, branch = sweep_cells(T)
        cells = (first, last, branch, (last - first + 1).astype(float)) if j % 2 else None
        jobs.append((T, 60 + 40 * j, 100 + j, cells, None if j == 2 else 50))
    inline = [uniform_batch(checker, PANDA, T, m, seed, 0.0, scorer, cells, want) for T, m, seed, cells, want in jobs]
    # The jobs' stages checked together (one FK and one check call per stage for all of them).
    together = uniform_batches(CollisionChecker(scene, robot=PANDA), PANDA, jobs, 0.0, scorer)
    pool = CheckPool(processes=2)
    try:
        batches = pool.submit_uniform_many(jobs, scene, PANDA, scorer=scorer).result()
        pool.submit_uniform_many(jobs, scene, PANDA, scorer=scorer).result()
        assert pool._scorer_arg(scorer) == "test:many"      # from now on it travels as its token
        pool.close()                                        # fresh workers: none keeps it
        again = pool.submit_uniform_many(jobs, scene, PANDA, scorer=scorer).result()
    finally:
        pool.close()
    for got in (together, batches, again):
        assert len(got) == len(jobs)
        for a, b in zip(got, inline):
            np.testing.assert_array_equal(a.q, b.q)
            np.testing.assert_array_equal(a.env_score, b.env_score)
            assert a.checked == b.checked and a.drawn == b.drawn
            if b.cell_checked is not None:
                np.testing.assert_array_equal(a.cell_checked, b.cell_checked)
    assert inline[2].checked == jobs[2][1] and 0 < sum(len(b.q) for b in inline)
    # A deadline already past: no job starts, each is None (not an empty batch: that would read
    # as a target with no solution at all).
    assert uniform_batches(checker, PANDA, jobs, 0.0, scorer, deadline=time.monotonic() - 1) == [None] * len(jobs)


def test_a_closed_form_task_stops_at_its_deadline_here_and_in_the_workers():
    """uniform_batch and submit_uniform with a deadline: no stage starts after it and none is
    planned to run far past it (STAGE_ROW_S), so a task of 20 000 draws given 30 ms stops
    early, keeping what it found (every one exact and free); given a deadline already past it
    comes back empty (drawn 0), from this process and from each worker's part."""
    from viik.collision import free_configurations
    from viik.inference.uniform_draws import STAGE_ROWS, uniform_batch

    scene = load_scene("env-5")
    checker = CollisionChecker(scene, robot=PANDA)
    T = PANDA.tcp_transform(free_configurations(scene, 1, 5, robot=PANDA))[0]
    m = 20_000
    uniform_batch(checker, PANDA, T, 64, 0, 0.0, None)     # warm
    t0 = time.monotonic()
    partial = uniform_batch(checker, PANDA, T, m, 1, 0.0, None, deadline=t0 + 0.03)
    assert 0 < partial.drawn < m and time.monotonic() - t0 < 0.03 + 0.5
    gone = uniform_batch(checker, PANDA, T, m, 1, 0.0, None, deadline=t0 - 1)
    assert gone.drawn == gone.checked == len(gone.q) == 0
    pool = CheckPool(processes=2)
    try:
        pool.submit_uniform(T, 600, scene, PANDA, seed=2).result()      # warm: the workers' checkers
        t0 = time.monotonic()
        parts = pool.submit_uniform(T, m, scene, PANDA, seed=2, deadline=t0 + 0.03).result()
        late = pool.submit_uniform(T, m, scene, PANDA, seed=2, deadline=time.monotonic() - 1).result()
    finally:
        pool.close()
    assert 0 < parts.drawn < m and late.drawn == late.checked == 0 and len(late.q) == 0
    for batch in (partial, parts):
        labels = checker.check(batch.q)
        assert len(batch.q) and not labels.self_collision.any() and not labels.env_collision.any()
        assert np.abs(PANDA.tcp_transform(batch.q) - T).max() < 1e-6
    # Without a deadline a stage is still at most STAGE_ROWS draws (where a deadline is looked at).
    from viik.inference.uniform_draws import _Draws

    draws = _Draws(PANDA, T, m, 0, 0.0, None, None)
    q, _ = draws.next_stage()
    assert len(q) <= STAGE_ROWS < m and draws.drawn == STAGE_ROWS
