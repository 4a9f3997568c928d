"""Load an auvtwin model file and predict the vehicle's speed, with the
standard library only.

A model file is what `auvtwin fit --model-out` writes, an identifier's history file
(`model-*.json`) or a model payload off the wire (all `{"schema": 1, "model":
{...}}`); a bare model object is taken too. The model is the lifted linear
predictor of docs/PROTOCOL.md: z = phi(v) (the speed, then Gaussian RBFs
exp(-|v - c|^2 / (2 sigma^2))), z+ = A z + B u(s) with u = s or |s| s,
v = C z. The arithmetic follows the Rust code's order, so the predictions
agree to rounding.

    python3 model.py MODEL.json --v0 0.2 --inputs 10,10,20,-5
    python3 model.py --check tests/data/model-vector.json   # exit 0 if it matches

`--check` reads test vectors written by the Rust code (each a model file,
v0, inputs and the Rust prediction) and compares.
"""

import argparse
import json
import math
import sys


def load(path):
    """The model object of a model file (enveloped or bare)."""
    with open(path, encoding="utf-8") as f:
        doc = json.load(f)
    if isinstance(doc, dict) and "model" in doc and "a" not in doc:
        if doc.get("schema") != 1:
            raise ValueError(f"{path}: schema {doc.get('schema')!r}, expected 1")
        return doc["model"]
    return doc


def input_of(model, s):
    """The model input u for a propeller speed s."""
    if model["input_map"] == "identity":
        return s
    if model["input_map"] == "signed-square":
        return abs(s) * s
    raise ValueError(f"unknown input map {model['input_map']!r}")


def lift(model, x):
    """phi(x): the state, then one Gaussian RBF per centre."""
    lifting = model["lifting"]
    k = -0.5 / (lifting["sigma"] * lifting["sigma"])
    out = list(x)
    for c in lifting["centers"]:
        d2 = 0.0
        for a, b in zip(x, c):
            d2 += (a - b) * (a - b)
        out.append(math.exp(k * d2))
    return out


def predict(model, x0, inputs):
    """The predicted states after each input, lifting only the first state."""
    a, b, c = model["a"], model["b"], model["c"]
    z = lift(model, x0)
    out = []
    for s in inputs:
        u = input_of(model, s)
        nxt = []
        for i, row in enumerate(a):
            acc = b[i][0] * u
            for aij, zj in zip(row, z):
                acc += aij * zj
            nxt.append(acc)
        z = nxt
        for crow in c:
            x = 0.0
            for cij, zj in zip(crow, z):
                x += cij * zj
            out.append(x)
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", nargs="?", help="model file")
    ap.add_argument("--v0", type=float, default=0.0, help="initial speed (m/s)")
    ap.add_argument("--inputs", default="", help="propeller speeds, comma-separated")
    ap.add_argument("--check", help="a test vector written by the Rust code")
    ap.add_argument("--tol", type=float, default=1e-12)
    args = ap.parse_args()
    if args.check:
        with open(args.check, encoding="utf-8") as f:
            cases = json.load(f)["cases"]
        worst, count = 0.0, 0
        for case in cases:
            file = case["model_file"]
            model = file["model"] if "a" not in file else file
            got = predict(model, [case["v0"]], case["inputs"])
            want = case["prediction"]
            if len(got) != len(want):
                print(f"length {len(got)} != {len(want)}", file=sys.stderr)
                return 1
            worst = max([worst] + [abs(g - w) for g, w in zip(got, want)])
            count += len(got)
        print(f"{count} predictions in {len(cases)} cases, largest difference {worst:.3e}")
        return 0 if worst <= args.tol else 1
    if not args.model:
        ap.error("a model file (or --check VECTOR) is needed")
    model = load(args.model)
    inputs = [float(s) for s in args.inputs.split(",") if s.strip()]
    for k, v in enumerate(predict(model, [args.v0], inputs), start=1):
        print(f"{k * model['dt']:.3f} {v:.12g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
