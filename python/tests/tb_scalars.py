"""Prints a TensorBoard run's scalars as JSON ({tag: [[step, value], ...]}),
read by TensorBoard's own EventAccumulator: the learner's Rust test
(cli/tests/learner.rs) compares them with its metrics.jsonl."""

import json
import sys

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

acc = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0, "histograms": 0})
acc.Reload()
out = {"scalars": {t: [[e.step, e.value] for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]},
       "histograms": {t: [[e.step, e.histogram_value.num] for e in acc.Histograms(t)] for t in acc.Tags()["histograms"]}}
print(json.dumps(out))
