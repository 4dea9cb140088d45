#!/usr/bin/python3
"""Writes tests/data/convert/: PyTorch models converted by tools/convert_torch.py, and their outputs.

    /usr/bin/python3 tools/gen_convert_fixtures.py [--out DIR]

Models (torch.nn, seeded, CPU, one thread), saved with torch.save(model.state_dict()) to a temporary .pt file
and converted by running tools/convert_torch.py on it (so the fixture is what the tool writes):

  mlp_bn:  PyG-style MLP 4 -> 8 -> 3: lins.0 Linear(4, 8), norms.0 the PyG BatchNorm wrapper (keys
           norms.0.module.*), ReLU, lins.1 Linear(8, 3). Three train-mode forwards on random batches of 16 move
           the running statistics (and set num_batches_tracked = 3). pprl type:
           nn::Mlp<float, nn::WithBatchNorm, nn::ReLU, 4, 8, 3>.
  head:    prediction_head = Conv1d(8, 6, 1) (weight [6, 8, 1]); stored [6, 8] by the SQUEEZE rule. pprl type:
           nn::Linear<8, 6> under the prefix "prediction_head.".

Files: <case>.safetensors (the converter's output, F32) and <case>_io.safetensors with `input` and `output`
(eval mode: mlp_bn input [5, 4] -> output [5, 3]; head input [7, 8] (7 points of 8 channels, the Conv1d sees
it as [1, 8, 7]) -> output [7, 6]).
"""

import argparse
import os
import subprocess
import sys
import tempfile

import torch
from torch import nn

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import safetensors_io  # noqa: E402


class BatchNormWrap(nn.Module):
    """torch_geometric.nn.norm.BatchNorm's layout: the BatchNorm1d is in .module."""

    def __init__(self, channels):
        super().__init__()
        self.module = nn.BatchNorm1d(channels)

    def forward(self, x):
        return self.module(x)


class PygMlp(nn.Module):
    """PyG's MLP layout: lins.i Linear, norms.i (wrapped BatchNorm) and ReLU between layers, plain last."""

    def __init__(self, widths):
        super().__init__()
        self.lins = nn.ModuleList(nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:]))
        self.norms = nn.ModuleList(BatchNormWrap(w) for w in widths[1:-1])

    def forward(self, x):
        for i, lin in enumerate(self.lins):
            x = lin(x)
            if i < len(self.norms):
                x = torch.relu(self.norms[i](x))
        return x


class Head(nn.Module):
    """The reference PPRL+Aux prediction head's layout: Conv1d(D, K*P, 1) on [B, D, L]."""

    def __init__(self, d, out):
        super().__init__()
        self.prediction_head = nn.Conv1d(d, out, 1)

    def forward(self, x):  # x: [points, d] -> [points, out]
        return self.prediction_head(x.t().unsqueeze(0)).squeeze(0).t()


def build_mlp_bn():
    torch.manual_seed(0)
    model = PygMlp([4, 8, 3])
    model.train()
    with torch.no_grad():
        for _ in range(3):
            model(torch.randn(16, 4) * 2.0 + 0.5)
    model.eval()
    x = torch.randn(5, 4)
    return model, x


def build_head():
    torch.manual_seed(1)
    model = Head(8, 6).eval()
    x = torch.randn(7, 8)
    return model, x


CASES = {"mlp_bn": build_mlp_bn, "head": build_head}


def convert_file(pt_path, out_path, extra_args=()):
    """Runs the converter as a user would; returns its stdout (raises on failure)."""
    cmd = [sys.executable, os.path.join(HERE, "convert_torch.py"), pt_path, out_path, *extra_args]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stdout}{res.stderr}")
    return res.stdout


def write_case(name, out_dir):
    model, x = CASES[name]()
    with torch.no_grad():
        y = model(x)
    with tempfile.TemporaryDirectory() as tmp:
        pt = os.path.join(tmp, f"{name}.pt")
        torch.save(model.state_dict(), pt)
        convert_file(pt, os.path.join(out_dir, f"{name}.safetensors"))
    safetensors_io.save(os.path.join(out_dir, f"{name}_io.safetensors"), {"input": x, "output": y},
                        metadata={"case": name, "torch_version": torch.__version__, "mode": "eval"})
    return model, x, y


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(HERE, "..", "tests", "data", "convert"))
    ap.add_argument("cases", nargs="*", default=list(CASES))
    args = ap.parse_args()
    torch.set_num_threads(1)
    os.makedirs(args.out, exist_ok=True)
    for name in args.cases:
        write_case(name, args.out)
        print(f"wrote {name}.safetensors and {name}_io.safetensors in {args.out}")


if __name__ == "__main__":
    main()
