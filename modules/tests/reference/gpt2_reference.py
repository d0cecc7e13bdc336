"""An independent GPT-2 forward pass in plain Python, for checking the controller.

Weights follow a fixed formula of each tensor's Hugging Face name and element index (the Rust
test builds the same ones); the script prints the final hidden states (after ln_f) of two
token sequences as JSON. Run: python3 modules/tests/reference/gpt2_reference.py > modules/src/tests/gpt2_reference.json
"""

import json
import math

CFG = dict(vocab_size=11, n_positions=8, n_embd=8, n_layer=2, n_head=2, layer_norm_epsilon=1e-5)
IDS = [[1, 2, 3, 4, 5], [6, 7, 8, 9, 10]]


def value(name, i):
    s = sum(name.encode())
    v = 0.05 * math.sin(0.37 * (i + 1) + 0.11 * len(name) + 0.013 * s)
    if name.endswith("ln_1.weight") or name.endswith("ln_2.weight") or name.endswith("ln_f.weight"):
        v += 1.0
    return v


def tensor(name, shape):
    n = 1
    for d in shape:
        n *= d
    flat = [value(name, i) for i in range(n)]
    if len(shape) == 1:
        return flat
    rows, cols = shape
    return [flat[r * cols:(r + 1) * cols] for r in range(rows)]


def layer_norm(x, w, b, eps):
    m = sum(x) / len(x)
    var = sum((v - m) ** 2 for v in x) / len(x)
    return [(v - m) / math.sqrt(var + eps) * w[k] + b[k] for k, v in enumerate(x)]


def dense(x, w, b):
    return [sum(x[i] * w[i][j] for i in range(len(x))) + b[j] for j in range(len(b))]


def gelu_new(x):
    return 0.5 * x * (1.0 + math.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3)))


def forward(ids):
    d, h = CFG["n_embd"], CFG["n_head"]
    dh = d // h
    eps = CFG["layer_norm_epsilon"]
    wte = tensor("wte.weight", (CFG["vocab_size"], d))
    wpe = tensor("wpe.weight", (CFG["n_positions"], d))
    x = [[wte[t][k] + wpe[p][k] for k in range(d)] for p, t in enumerate(ids)]
    T = len(ids)
    for layer in range(CFG["n_layer"]):
        p = "h.%d." % layer
        g = lambda n, s: tensor(p + n, s)
        a_in = [layer_norm(v, g("ln_1.weight", (d,)), g("ln_1.bias", (d,)), eps) for v in x]
        qkv = [dense(v, g("attn.c_attn.weight", (d, 3 * d)), g("attn.c_attn.bias", (3 * d,))) for v in a_in]
        out = [[0.0] * d for _ in range(T)]
        for head in range(h):
            q = [r[head * dh:(head + 1) * dh] for r in qkv]
            k = [r[d + head * dh:d + (head + 1) * dh] for r in qkv]
            v = [r[2 * d + head * dh:2 * d + (head + 1) * dh] for r in qkv]
            for t in range(T):
                scores = [sum(q[t][i] * k[s][i] for i in range(dh)) / math.sqrt(dh) for s in range(t + 1)]
                m = max(scores)
                e = [math.exp(sc - m) for sc in scores]
                z = sum(e)
                for i in range(dh):
                    out[t][head * dh + i] = sum(e[s] / z * v[s][i] for s in range(t + 1))
        proj = [dense(o, g("attn.c_proj.weight", (d, d)), g("attn.c_proj.bias", (d,))) for o in out]
        x = [[a + b for a, b in zip(u, w)] for u, w in zip(x, proj)]
        m_in = [layer_norm(v, g("ln_2.weight", (d,)), g("ln_2.bias", (d,)), eps) for v in x]
        hid = [[gelu_new(y) for y in dense(v, g("mlp.c_fc.weight", (d, 4 * d)), g("mlp.c_fc.bias", (4 * d,)))] for v in m_in]
        mlp = [dense(v, g("mlp.c_proj.weight", (4 * d, d)), g("mlp.c_proj.bias", (d,))) for v in hid]
        x = [[a + b for a, b in zip(u, w)] for u, w in zip(x, mlp)]
    return [layer_norm(v, tensor("ln_f.weight", (d,)), tensor("ln_f.bias", (d,)), eps) for v in x]


print(json.dumps({"config": CFG, "ids": IDS, "hidden": [forward(ids) for ids in IDS]}))
