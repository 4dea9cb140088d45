#!/usr/bin/python3
"""Converts a PyTorch checkpoint into a safetensors file that pprl's load_state_dict reads.

    /usr/bin/python3 tools/convert_torch.py CHECKPOINT.pt OUT.safetensors [--rules RULES.json] [--key KEY]
        [--no-default-rules] [--pythonpath DIR] [--expect TEMPLATE.safetensors] [--allow-unmapped] [--dry-run]

Input (torch.load, on the CPU): a state_dict; a dict holding one under a common key ("state_dict",
"model_state_dict", "model", "agent_state_dict", "agent", "net", "encoder"; --key picks another, dotted keys
descend: --key agent_state_dict.encoder); or a whole nn.Module saved with torch.save(model) (its classes must
be importable: --pythonpath adds their folder).

Every key goes through the name table below (RULES, then the rules of --rules FILE, in order; each rule
rewrites the name the previous ones produced), then the reshape table (SQUEEZE), then floating-point tensors
are written as float32 with tools/safetensors_io.py (written to OUT.tmp, then renamed).

Output on stdout: every rename ("rename OLD -> NEW"), every dropped key, every reshape, the keys no rule
touched ("kept") and every key that could not be converted ("UNMAPPED KEY: why": a non-floating-point tensor,
a non-tensor entry, a squeeze rule on a tensor whose last dimension is not 1, two keys renamed to the same
name). Unmapped keys make the exit status 1 and nothing is written, unless --allow-unmapped (then they are
left out). With --expect TEMPLATE (a file pprl wrote with save_state_dict for the target model, so it has the
model's exact names and shapes) the result is also compared with the template: a missing key, an extra key or
a shape mismatch is listed and makes the exit status 1.

Rules file (JSON): a list of rules, each an object with one of
    {"prefix": "gpt_encoder.transformer_encoder.", "replace": "transformer_encoder."}   keys starting with it
    {"regex": "^module\\.", "replace": ""}          Python re.sub, first match only; \\1 etc. allowed
    {"prefix": "critic.", "drop": true}             (or "regex") the key is left out
    {"squeeze": "(^|\\.)decoder_head\\.weight$"}    one more SQUEEZE pattern
"""

import argparse
import json
import os
import re
import sys

# ---------------------------------------------------------------------------------------------------------------
# The name table: edit here, or pass --rules FILE (applied after these; --no-default-rules drops these).
# (kind, pattern, replacement): kind "prefix" replaces a leading `pattern` by `replacement`; kind "regex" is
# re.sub(pattern, replacement, key, count=1). A replacement of None drops the key. Applied in order, each to the
# result of the previous ones.
RULES = [
    # nn.DataParallel / DistributedDataParallel wrap the whole model in "module."
    ("regex", r"^module\.", ""),
    # PyG's BatchNorm wrapper (torch_geometric.nn.norm.BatchNorm keeps the BatchNorm1d in .module):
    # norms.i.module.{weight,bias,running_mean,running_var} -> norms.i.{...} (pprl's nn::Mlp / nn::BatchNorm)
    ("regex", r"(^|\.)norms\.(\d+)\.module\.", r"\1norms.\2."),
    # BatchNorm step counters: pprl does not use them
    ("regex", r"(^|\.)num_batches_tracked$", None),
    # Examples for the reference PPRL+Aux checkpoint (not verified against one, see the README; uncomment or pass
    # them with --rules):
    # ("prefix", "gpt_encoder.transformer_encoder.", "transformer_encoder."),
    # ("prefix", "critic.", None),
]

# The reshape table: a tensor whose (renamed) key matches one of these and whose shape is [out, in, 1] (a Conv1d
# with kernel size 1) is stored as the [out, in] Linear weight pprl uses. The reference PPRL+Aux prediction head
# is Conv1d(D, K*P, 1): [K*P, D, 1] -> [K*P, D]. A matching key with another shape is an error (UNMAPPED).
SQUEEZE = [
    r"(^|\.)prediction_head\.weight$",
]

# Keys under which training scripts commonly store the state_dict, tried in this order.
COMMON_KEYS = ["state_dict", "model_state_dict", "model", "agent_state_dict", "agent", "net", "encoder"]
# ---------------------------------------------------------------------------------------------------------------


def parse_rules_file(path):
    """--rules JSON -> (rules, squeeze patterns). Raises ValueError naming the bad entry."""
    with open(path, "r", encoding="utf-8") as f:
        data = json.load(f)
    if not isinstance(data, list):
        raise ValueError(f"{path}: expected a JSON list of rules")
    rules, squeeze = [], []
    for i, r in enumerate(data):
        if not isinstance(r, dict):
            raise ValueError(f"{path}: rule {i} is not an object")
        if "squeeze" in r:
            re.compile(r["squeeze"])
            squeeze.append(r["squeeze"])
            continue
        kinds = [k for k in ("prefix", "regex") if k in r]
        if len(kinds) != 1:
            raise ValueError(f"{path}: rule {i} needs exactly one of \"prefix\", \"regex\", \"squeeze\"")
        kind = kinds[0]
        if r.get("drop"):
            repl = None
        elif "replace" in r and isinstance(r["replace"], str):
            repl = r["replace"]
        else:
            raise ValueError(f"{path}: rule {i} needs \"replace\" (a string) or \"drop\": true")
        if kind == "regex":
            re.compile(r["regex"])
        rules.append((kind, r[kind], repl))
    return rules, squeeze


def apply_rules(key, rules):
    """The new name of `key` (None: dropped) and whether any rule changed it."""
    name = key
    for kind, pattern, repl in rules:
        if kind == "prefix":
            if not name.startswith(pattern):
                continue
            if repl is None:
                return None, True
            name = repl + name[len(pattern):]
        else:
            if re.search(pattern, name) is None:
                continue
            if repl is None:
                return None, True
            name = re.sub(pattern, repl, name, count=1)
    return name, name != key


def find_state_dict(obj, key=None):
    """The state_dict (name -> value) inside what torch.load returned, and where it was found."""
    import torch

    where = "the file"
    if key:
        for part in key.split("."):
            if isinstance(obj, torch.nn.Module):
                obj = obj.state_dict()
            if not isinstance(obj, dict) or part not in obj:
                raise ValueError(f"--key {key}: no entry '{part}' in {where}"
                                 + (f" (keys: {', '.join(map(str, obj))})" if isinstance(obj, dict) else ""))
            obj = obj[part]
            where = f"'{part}'"
    if isinstance(obj, torch.nn.Module):
        return obj.state_dict(), f"{where} (a whole {type(obj).__name__} module)"
    if not isinstance(obj, dict):
        raise ValueError(f"{where} holds a {type(obj).__name__}, not a state_dict, a dict or an nn.Module")
    if obj and all(torch.is_tensor(v) for v in obj.values()):
        return obj, where
    if not key:
        for k in COMMON_KEYS:
            if k in obj and isinstance(obj[k], (dict, torch.nn.Module)):
                sd, inner = find_state_dict(obj[k])
                return sd, f"'{k}' of {where}" if inner == "the file" else f"'{k}' ({inner})"
    if any(torch.is_tensor(v) for v in obj.values()):
        return obj, f"{where} (a state_dict with non-tensor entries)"  # convert() lists those as UNMAPPED
    names = [str(k) for k in obj]
    listed = ", ".join(names[:20]) + (f", ... ({len(names)} keys)" if len(names) > 20 else "")
    raise ValueError(f"{where} is a dict without tensors and without a state_dict under the usual keys "
                     f"({', '.join(COMMON_KEYS)}); its keys are: {listed}; pass --key")


def convert(state_dict, rules, squeeze):
    """Applies the tables. Returns (tensors name -> float32 numpy array, report dict of lists)."""
    import torch

    report = {"rename": [], "drop": [], "reshape": [], "kept": [], "unmapped": []}
    out = {}
    source_of = {}
    squeeze_re = [re.compile(p) for p in squeeze]
    for key, value in state_dict.items():
        key = str(key)
        if not torch.is_tensor(value):
            report["unmapped"].append((key, f"not a tensor ({type(value).__name__})"))
            continue
        name, changed = apply_rules(key, rules)
        if name is None:
            report["drop"].append(key)
            continue
        if not (value.is_floating_point()):
            report["unmapped"].append((key, f"dtype {value.dtype} is not floating point (pprl loads float tensors)"))
            continue
        if name in source_of:
            report["unmapped"].append((key, f"renamed to '{name}', which '{source_of[name]}' is renamed to as well"))
            continue
        t = value.detach().cpu().to(torch.float32).contiguous()
        if any(r.search(name) for r in squeeze_re):
            shape = list(t.shape)
            if len(shape) != 3 or shape[2] != 1:
                report["unmapped"].append(
                    (key, f"matches a squeeze rule but has shape {shape}, not [out, in, 1] (a kernel-size-1 Conv1d)"))
                continue
            t = t.reshape(shape[0], shape[1])
            report["reshape"].append((name, shape, list(t.shape)))
        if changed:
            report["rename"].append((key, name))
        else:
            report["kept"].append(key)
        source_of[name] = key
        out[name] = t.numpy()
    return out, report


def compare_with_template(tensors, template):
    """Differences between the converted tensors and a pprl checkpoint of the target model."""
    problems = []
    for k in sorted(set(template) - set(tensors)):
        problems.append(f"missing: the model needs '{k}' {list(template[k].shape)}")
    for k in sorted(set(tensors) - set(template)):
        problems.append(f"extra: '{k}' {list(tensors[k].shape)} is not in the model")
    for k in sorted(set(tensors) & set(template)):
        if tuple(tensors[k].shape) != tuple(template[k].shape):
            problems.append(f"shape: '{k}' is {list(tensors[k].shape)}, the model expects {list(template[k].shape)}")
    return problems


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint", help="PyTorch file (torch.save of a state_dict, a dict holding one, or a module)")
    ap.add_argument("out", help="safetensors file to write")
    ap.add_argument("--rules", action="append", default=[], help="JSON rules file (repeatable), after the defaults")
    ap.add_argument("--no-default-rules", action="store_true", help="do not apply RULES / SQUEEZE of this file")
    ap.add_argument("--key", help="where the state_dict is in the loaded dict (dotted for nested dicts)")
    ap.add_argument("--pythonpath", action="append", default=[], help="folder to import a whole module's classes from")
    ap.add_argument("--expect", help="a pprl checkpoint of the target model: compare names and shapes with it")
    ap.add_argument("--allow-unmapped", action="store_true", help="leave unconvertible keys out instead of failing")
    ap.add_argument("--dry-run", action="store_true", help="print the report, write nothing")
    args = ap.parse_args(argv)

    sys.path[:0] = [os.path.abspath(p) for p in args.pythonpath]
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import torch
    import safetensors_io

    rules = [] if args.no_default_rules else list(RULES)
    squeeze = [] if args.no_default_rules else list(SQUEEZE)
    try:
        for path in args.rules:
            r, s = parse_rules_file(path)
            rules += r
            squeeze += s
    except (OSError, ValueError, re.error) as e:
        print(f"convert_torch: bad rules file: {e}", file=sys.stderr)
        return 2

    try:
        obj = torch.load(args.checkpoint, map_location="cpu")
    except Exception as e:  # unpickling errors come in many types
        print(f"convert_torch: cannot load '{args.checkpoint}': {type(e).__name__}: {e}", file=sys.stderr)
        if isinstance(e, (AttributeError, ModuleNotFoundError, ImportError)):
            print("convert_torch: a whole module needs its classes importable: pass --pythonpath DIR",
                  file=sys.stderr)
        return 2
    try:
        state_dict, where = find_state_dict(obj, args.key)
    except ValueError as e:
        print(f"convert_torch: {args.checkpoint}: {e}", file=sys.stderr)
        return 2
    print(f"state_dict: {len(state_dict)} entries from {where}")

    tensors, rep = convert(state_dict, rules, squeeze)
    for old, new in rep["rename"]:
        print(f"rename  {old} -> {new}")
    for key in rep["drop"]:
        print(f"drop    {key}")
    for name, before, after in rep["reshape"]:
        print(f"reshape {name} {before} -> {after}")
    for key in rep["kept"]:
        print(f"kept    {key}")
    for key, why in rep["unmapped"]:
        print(f"UNMAPPED {key}: {why}")
    print(f"{len(tensors)} tensors: {len(rep['rename'])} renamed, {len(rep['kept'])} kept, "
          f"{len(rep['reshape'])} reshaped, {len(rep['drop'])} dropped, {len(rep['unmapped'])} unmapped")

    failed = bool(rep["unmapped"]) and not args.allow_unmapped
    if args.expect:
        problems = compare_with_template(tensors, safetensors_io.load(args.expect))
        for p in problems:
            print(f"TEMPLATE {p}")
        print(f"template {args.expect}: {len(problems)} differences")
        failed = failed or bool(problems)
    if failed:
        print("convert_torch: not written (see UNMAPPED / TEMPLATE above)", file=sys.stderr)
        return 1
    if args.dry_run:
        return 0
    tmp = args.out + ".tmp"
    safetensors_io.save(tmp, tensors, metadata={"format": "pt", "converted_from": os.path.basename(args.checkpoint)})
    os.replace(tmp, args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
