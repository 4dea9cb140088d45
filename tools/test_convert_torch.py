#!/usr/bin/python3
"""Tests tools/convert_torch.py end to end (runs the converter as a command). No pytest needed:

    /usr/bin/python3 tools/test_convert_torch.py      # exit status 0 when every check passes, 1 otherwise

Needs Debian's python3-torch (scripts/setup.sh --with-torch); CI has no torch and does not run it. Checks:
state_dict / whole module / dict holding a state_dict inputs give the same tensors, the PyG BatchNorm wrapper
keys, the dropped counters, the Conv1d head reshape (and no reshape of another kernel-size-1 Conv1d), values
bit-exact in float32, --rules (prefix, regex, drop, squeeze), --key, --expect, --pythonpath, the failure exits
(integer tensor, non-tensor entry, head of kernel size 3, rename collision, template mismatch), and that the
committed tests/data/convert files are what tools/gen_convert_fixtures.py writes now.
"""

import json
import os
import subprocess
import sys
import tempfile
import textwrap

import numpy as np
import torch
from torch import nn

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import gen_convert_fixtures as fixtures  # noqa: E402
import safetensors_io  # noqa: E402

failures = []


def check(cond, what):
    if not cond:
        failures.append(what)
        print(f"FAIL {what}")


def run(*args):
    res = subprocess.run([sys.executable, os.path.join(HERE, "convert_torch.py"), *map(str, args)],
                         capture_output=True, text=True)
    return res.returncode, res.stdout + res.stderr


class Model(nn.Module):
    """An encoder MLP in PyG's layout, an unrelated kernel-size-1 Conv1d and the PPRL+Aux head layout."""

    def __init__(self, d=8, k=4, p=3):
        super().__init__()
        self.mlp = fixtures.PygMlp([5, 16, d, d])
        self.mixer = nn.Conv1d(d, d, 1)  # kernel 1 but not the head: must stay [d, d, 1]
        self.prediction_head = nn.Conv1d(d, k * p, 1)


def make_model():
    torch.manual_seed(123)
    m = Model()
    m.train()
    with torch.no_grad():
        m.mlp(torch.randn(10, 5))
    return m


def expected_tensors(m):
    """What the converter should write for make_model()."""
    sd = m.state_dict()
    out = {}
    for k, v in sd.items():
        if k.endswith("num_batches_tracked"):
            continue
        name = k.replace(".module.", ".") if ".norms." in "." + k else k
        t = v.detach().float().numpy()
        if name == "prediction_head.weight":
            t = t.reshape(t.shape[0], t.shape[1])
        out[name] = t
    return out


def same(a, b, what):
    check(sorted(a) == sorted(b), f"{what}: keys {sorted(a)} != {sorted(b)}")
    for k in set(a) & set(b):
        check(a[k].shape == b[k].shape, f"{what}: '{k}' shape {a[k].shape} != {b[k].shape}")
        check(a[k].dtype == np.float32, f"{what}: '{k}' dtype {a[k].dtype}")
        if a[k].shape == b[k].shape:
            check(np.array_equal(a[k], b[k]), f"{what}: '{k}' values differ")


def main():
    torch.set_num_threads(1)
    # built through the module's importable name, so that torch.save(m) pickles test_convert_torch.Model (the
    # converter, run as another process, imports it from tools/), not __main__.Model
    import test_convert_torch as me

    m = me.make_model()
    want = expected_tensors(m)
    check("mlp.norms.0.weight" in want and "mlp.norms.1.running_var" in want, "expected keys built")
    check(want["prediction_head.weight"].shape == (12, 8), "head shape in the expectation")
    check(want["mixer.weight"].shape == (8, 8, 1), "mixer keeps its kernel dimension")
    with tempfile.TemporaryDirectory() as tmp:
        j = lambda name: os.path.join(tmp, name)  # noqa: E731

        # 1. a plain state_dict
        torch.save(m.state_dict(), j("sd.pt"))
        rc, out = run(j("sd.pt"), j("sd.safetensors"))
        check(rc == 0, f"state_dict converts (rc {rc}):\n{out}")
        if rc == 0:
            same(safetensors_io.load(j("sd.safetensors")), want, "state_dict")
        for line in ("rename  mlp.norms.0.module.weight -> mlp.norms.0.weight",
                     "rename  mlp.norms.1.module.running_mean -> mlp.norms.1.running_mean",
                     "drop    mlp.norms.0.module.num_batches_tracked",
                     "reshape prediction_head.weight [12, 8, 1] -> [12, 8]",
                     "kept    mixer.weight"):
            check(line in out, f"report has '{line}':\n{out}")
        check("UNMAPPED" not in out, "nothing unmapped")

        # 2. a whole module (classes importable from tools/, where the converter looks first)
        torch.save(m, j("whole.pt"))
        rc, out = run(j("whole.pt"), j("whole.safetensors"))
        check(rc == 0 and "a whole Model module" in out, f"whole module converts (rc {rc}):\n{out}")
        if rc == 0:
            same(safetensors_io.load(j("whole.safetensors")), want, "whole module")

        # 3. a training checkpoint dict: found under a common key, or under --key
        torch.save({"agent_state_dict": m.state_dict(), "step": 7, "optim": {"lr": 1e-3}}, j("ckpt.pt"))
        rc, out = run(j("ckpt.pt"), j("ckpt.safetensors"))
        check(rc == 0 and "'agent_state_dict'" in out, f"dict with agent_state_dict converts (rc {rc}):\n{out}")
        if rc == 0:
            same(safetensors_io.load(j("ckpt.safetensors")), want, "agent_state_dict")
        torch.save({"snapshot": {"weights": m}, "step": 7}, j("nested.pt"))
        rc, out = run(j("nested.pt"), j("nested.safetensors"))
        check(rc == 2 and "pass --key" in out, f"unknown layout asks for --key (rc {rc}):\n{out}")
        rc, out = run(j("nested.pt"), j("nested.safetensors"), "--key", "snapshot.weights")
        check(rc == 0, f"--key snapshot.weights (rc {rc}):\n{out}")
        if rc == 0:
            same(safetensors_io.load(j("nested.safetensors")), want, "--key")

        # 4. a rules file: prefix rename, regex rename, drop, extra squeeze
        rules = [{"prefix": "mlp.", "replace": "tokenizer.mlp_1."},
                 {"regex": r"^mixer\.(weight|bias)$", "replace": r"decoder_head.\1"},
                 {"squeeze": r"^decoder_head\.weight$"},
                 {"prefix": "prediction_head.", "drop": True}]
        with open(j("rules.json"), "w") as f:
            json.dump(rules, f)
        rc, out = run(j("sd.pt"), j("rules.safetensors"), "--rules", j("rules.json"))
        check(rc == 0, f"rules file (rc {rc}):\n{out}")
        if rc == 0:
            got = safetensors_io.load(j("rules.safetensors"))
            ruled = {}
            for k, v in want.items():
                if k.startswith("prediction_head."):
                    continue
                if k.startswith("mlp."):
                    k = "tokenizer.mlp_1." + k[4:]
                if k == "mixer.weight":
                    k, v = "decoder_head.weight", v.reshape(8, 8)
                if k == "mixer.bias":
                    k = "decoder_head.bias"
                ruled[k] = v
            same(got, ruled, "rules file")
        check("rename  mlp.norms.0.module.bias -> tokenizer.mlp_1.norms.0.bias" in out,
              f"rules chain after the defaults:\n{out}")
        check("drop    prediction_head.weight" in out, "drop rule reported")
        with open(j("bad_rules.json"), "w") as f:
            json.dump([{"prefix": "a.", "regex": "b"}], f)
        rc, out = run(j("sd.pt"), j("x.safetensors"), "--rules", j("bad_rules.json"))
        check(rc == 2 and "exactly one of" in out, f"a malformed rule is refused (rc {rc}):\n{out}")

        # 5. --expect: a template with pprl's names and shapes
        tmpl = {k: np.zeros_like(v) for k, v in want.items()}
        safetensors_io.save(j("tmpl.safetensors"), tmpl)
        rc, out = run(j("sd.pt"), j("e.safetensors"), "--expect", j("tmpl.safetensors"))
        check(rc == 0 and "0 differences" in out, f"template matches (rc {rc}):\n{out}")
        tmpl2 = dict(tmpl)
        del tmpl2["mixer.bias"]
        tmpl2["encoder.extra"] = np.zeros(3, np.float32)
        tmpl2["prediction_head.weight"] = np.zeros((12, 9), np.float32)
        safetensors_io.save(j("tmpl2.safetensors"), tmpl2)
        rc, out = run(j("sd.pt"), j("e2.safetensors"), "--expect", j("tmpl2.safetensors"))
        check(rc == 1 and not os.path.exists(j("e2.safetensors")), f"template mismatch fails (rc {rc}):\n{out}")
        for line in ("TEMPLATE missing: the model needs 'encoder.extra' [3]",
                     "TEMPLATE extra: 'mixer.bias' [8] is not in the model",
                     "TEMPLATE shape: 'prediction_head.weight' is [12, 8], the model expects [12, 9]",
                     "3 differences"):
            check(line in out, f"template report has '{line}':\n{out}")

        # 6. what cannot be converted is listed, and nothing is written (unless --allow-unmapped)
        sd = dict(m.state_dict())
        sd["step_counter"] = torch.tensor([3], dtype=torch.int64)
        sd["note"] = "not a tensor"
        sd["norms.0.weight"] = torch.ones(16)  # collides with nothing: top-level, kept
        sd["mlp.norms.0.weight"] = torch.ones(16)  # collides with the renamed mlp.norms.0.module.weight
        torch.save(sd, j("bad.pt"))
        rc, out = run(j("bad.pt"), j("bad.safetensors"))
        check(rc == 1 and not os.path.exists(j("bad.safetensors")), f"unmapped keys fail (rc {rc}):\n{out}")
        for frag in ("UNMAPPED step_counter: dtype torch.int64 is not floating point",
                     "UNMAPPED note: not a tensor (str)",
                     "UNMAPPED mlp.norms.0.weight: renamed to 'mlp.norms.0.weight', which "
                     "'mlp.norms.0.module.weight' is renamed to as well",
                     "3 unmapped"):
            check(frag in out, f"unmapped report has '{frag}':\n{out}")
        rc, out = run(j("bad.pt"), j("bad.safetensors"), "--allow-unmapped")
        check(rc == 0, f"--allow-unmapped writes (rc {rc}):\n{out}")
        if rc == 0:
            got = safetensors_io.load(j("bad.safetensors"))
            check("step_counter" not in got and "note" not in got and "norms.0.weight" in got, "unmapped left out")
        head3 = {"prediction_head.weight": torch.zeros(12, 8, 3), "prediction_head.bias": torch.zeros(12)}
        torch.save(head3, j("head3.pt"))
        rc, out = run(j("head3.pt"), j("head3.safetensors"))
        check(rc == 1 and "matches a squeeze rule but has shape [12, 8, 3]" in out,
              f"kernel-size-3 head refused (rc {rc}):\n{out}")

        # 7. a whole module whose class lives elsewhere needs --pythonpath
        moddir = j("mods")
        os.makedirs(moddir)
        with open(os.path.join(moddir, "convert_test_user_model.py"), "w") as f:
            f.write(textwrap.dedent("""
                from torch import nn
                class UserModel(nn.Module):
                    def __init__(self):
                        super().__init__()
                        self.norms = nn.ModuleList([nn.Module()])
                        self.norms[0].module = nn.BatchNorm1d(3)
            """))
        sys.path.insert(0, moddir)
        import convert_test_user_model

        torch.save(convert_test_user_model.UserModel(), j("user.pt"))
        rc, out = run(j("user.pt"), j("user.safetensors"))
        check(rc == 2 and "--pythonpath" in out, f"missing class explained (rc {rc}):\n{out}")
        rc, out = run(j("user.pt"), j("user.safetensors"), "--pythonpath", moddir)
        check(rc == 0, f"--pythonpath (rc {rc}):\n{out}")
        if rc == 0:
            got = safetensors_io.load(j("user.safetensors"))
            check(sorted(got) == ["norms.0.bias", "norms.0.running_mean", "norms.0.running_var", "norms.0.weight"],
                  f"user model keys {sorted(got)}")

        # 8. the committed C++ fixtures are what the generator writes now
        gen = j("gen")
        os.makedirs(gen)
        for name in fixtures.CASES:
            fixtures.write_case(name, gen)
            for suffix in ("", "_io"):
                fn = f"{name}{suffix}.safetensors"
                committed = os.path.join(HERE, "..", "tests", "data", "convert", fn)
                with open(os.path.join(gen, fn), "rb") as a, open(committed, "rb") as b:
                    check(a.read() == b.read(), f"tests/data/convert/{fn} is reproducible")
        # and the fixture's model output is reproduced from the converted file by a plain NumPy forward
        st = safetensors_io.load(os.path.join(gen, "mlp_bn.safetensors"))
        io = safetensors_io.load(os.path.join(gen, "mlp_bn_io.safetensors"))
        x = io["input"].astype(np.float64)
        z = x @ st["lins.0.weight"].T + st["lins.0.bias"]
        z = (z - st["norms.0.running_mean"]) / np.sqrt(st["norms.0.running_var"] + 1e-5) * st["norms.0.weight"] \
            + st["norms.0.bias"]
        y = np.maximum(z, 0) @ st["lins.1.weight"].T + st["lins.1.bias"]
        check(np.abs(y - io["output"]).max() < 1e-5, f"NumPy forward of the converted MLP: {np.abs(y - io['output']).max()}")

    if failures:
        print(f"test_convert_torch: {len(failures)} checks failed")
        return 1
    print("test_convert_torch: all checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
