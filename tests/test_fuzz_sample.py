"""A seeded sample of the fuzz suite (tests/fuzz.py; the whole of it is `make fuzz`)."""

import fuzz


def test_a_sample_of_the_fuzz_suite_keeps_every_promise(tmp_path):
    outcomes = fuzz.run_suite(tmp_path, byte_count=18, semantic=True, seed=17, sample=14)
    assert len(outcomes) == 14
    broken = [f"{o.case}: {o.problem}" for o in outcomes if o.problem]
    assert not broken, broken
