"""One side of the old/new timing: builds the cpu preset's train step, the ablation's and batch-1 inference once,
then times what the driver asks for on stdin, one JSON line per answer."""
import json
import sys
import time

import nsactor.agents.nsactor as N
import torch
from nsactor.agents.benchmarks import _train_step_of, cpu_variant, language_encoder, observation_batch
from nsactor.modules.teachers import SemanticLabelTeacher

torch.set_num_threads(2)
torch.manual_seed(0)
enc = language_encoder()
batch, labels = observation_batch(8, nerf_views=0, seed=0)
teacher = SemanticLabelTeacher(labels, enc)
actor, _, step = _train_step_of(cpu_variant("var"), enc, teacher, batch)
_, _, step_none = _train_step_of(cpu_variant("none"), enc, teacher, batch)
actor.eval()
one = batch[:1].clone()


def infer():
    with torch.no_grad():
        actor(one.clone())


fns = {"train": step, "none": step_none, "infer": infer}
for f in fns.values():  # warm-up
    f()
    f()
print(json.dumps({"ready": N.__file__}), flush=True)
for line in sys.stdin:
    name, n = line.split()
    t = []
    for _ in range(int(n)):
        t0 = time.perf_counter()
        fns[name]()
        t.append(time.perf_counter() - t0)
    print(json.dumps({"name": name, "ms": [1000 * x for x in t]}), flush=True)
