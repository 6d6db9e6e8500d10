"""The corpus of bad inputs (tests/robustness/corpus.py) run through every command: each case
exits with its code, says what is wrong and where in one line, shows no traceback, and leaves
the store listing every good run with its samples (and nothing else)."""

from __future__ import annotations

import pytest

from tests.robustness.corpus import Env, all_cases
from tests.robustness.helpers import assert_refused, assert_still_lists, cli, toothscan

CASES = all_cases()


def test_the_corpus_is_large_and_its_names_unique():
    names = [case.name for case in CASES]
    assert len(names) >= 300
    assert len(set(names)) == len(names)


@pytest.mark.parametrize("case", CASES, ids=[case.name for case in CASES])
def test_bad_input(case, good, plan_path, design_path, exports, tmp_path):
    run_id = next(iter(good.runs))
    env = Env(tmp_path, good.path, design_path, plan_path, exports["csv"], exports["jsonl"],
              run_id)
    run = case.make(env)
    if run.isolated:
        done = toothscan(*run.args, timeout=60)
        result = (done.returncode, done.stdout, done.stderr)
    else:
        result = cli(*run.args)
    assert_refused(result, run.code, *run.needles)
    assert_still_lists(good.path, good.runs)
