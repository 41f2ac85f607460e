"""benchmarks/gc_pauses.py: the collection log sees collections, and each mode holds only for its episode."""

import gc


class _StateProbe:
    """A policy stand-in that records the collector's state at every act() and starts one collection."""

    def __init__(self):
        self.seen = []

    def reset(self, num_envs):
        pass

    def act(self, obs):
        self.seen.append((gc.isenabled(), gc.get_freeze_count() > 0))
        if len(self.seen) == 3:
            gc.collect(0)
        return None


def test_collection_log_records_the_generation(import_benchmark):
    bench = import_benchmark("gc_pauses")
    log = bench.CollectionLog()
    threshold = gc.get_threshold()
    gc.set_threshold(10**6)  # no automatic collection between the two explicit ones
    gc.callbacks.append(log)
    try:
        gc.collect(1)
        gc.collect()
    finally:
        gc.callbacks.remove(log)
        gc.set_threshold(*threshold)
    assert log.started == [1, 2]
    log.clear()
    assert log.started == []


def test_each_mode_holds_for_its_episode_only(import_benchmark):
    bench = import_benchmark("gc_pauses")
    log = bench.CollectionLog()
    assert gc.isenabled() and gc.get_freeze_count() == 0
    threshold = gc.get_threshold()
    gc.set_threshold(10**6)  # no automatic collection: only the probe's own gc.collect(0) may show up
    gc.callbacks.append(log)
    try:
        for mode, want in [("default", (True, False)), ("frozen", (True, True)), ("disabled", (False, False))]:
            probe = _StateProbe()
            ms, gens = bench.episode(probe, {}, mode, block=6, warmup=2, log=log)
            assert set(probe.seen) == {want}, mode
            assert len(ms) == len(gens) == 4  # the two warm-up steps are not timed
            assert gens == [0, -1, -1, -1]  # the third step (the first timed one) ran a generation-0 collection
            assert gc.isenabled() and gc.get_freeze_count() == 0, f"{mode} leaked into the next episode"
    finally:
        gc.callbacks.remove(log)
        gc.set_threshold(*threshold)
