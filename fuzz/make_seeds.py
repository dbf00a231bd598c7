#!/usr/bin/env python3
"""Writes the seed corpora fuzz/corpus/<target>/ from small valid files.

Usage: python3 fuzz/make_seeds.py [path/to/facecal]   (default: target/release/facecal)
The rig and glTF seeds come from `facecal rig import` / `rig export` on a 4-vertex rig.
"""
import io, os, struct, subprocess, sys, tempfile, zipfile

root = os.path.dirname(os.path.abspath(__file__))
facecal = os.path.abspath(sys.argv[1] if len(sys.argv) > 1 else
                          os.path.join(root, "..", "target", "release", "facecal"))


def put(target, name, data):
    d = os.path.join(root, "corpus", target)
    os.makedirs(d, exist_ok=True)
    if isinstance(data, str):
        data = data.encode()
    with open(os.path.join(d, name), "wb") as f:
        f.write(data)


def npy(shape, values, dtype="<f8", fortran=False):
    header = "{'descr': '%s', 'fortran_order': %s, 'shape': (%s), }" % (
        dtype, "True" if fortran else "False",
        "".join("%d," % s for s in shape) if len(shape) == 1 else ", ".join(map(str, shape)))
    pad = 64 - (10 + len(header) + 1) % 64
    header = header + " " * pad + "\n"
    fmt = {"<f8": "<d", "<f4": "<f", "<i8": "<q", ">f8": ">d"}[dtype]
    body = b"".join(struct.pack(fmt, v) for v in values)
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode() + body


def npz(arrays):
    b = io.BytesIO()
    with zipfile.ZipFile(b, "w", zipfile.ZIP_STORED) as z:
        for name, data in arrays:
            z.writestr(name + ".npy", data)
    return b.getvalue()


QUAD = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n"
JAW = "v 0 -0.5 0\nv 1 -0.5 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n"
BLINK = "v 0 0 0\nv 1 0 0\nv 1 0.8 0.1\nv 0 1 0\nf 1 2 3\nf 1 3 4\n"

# OBJ
put("obj", "quad.obj", QUAD)
put("obj", "tris.obj", BLINK)
put("obj", "normals.obj", "# c\ng head\nusemtl skin\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\n")
put("obj", "points.obj", "v 0 0 0 1\nv 1e-3 -2.5E+2 3\n")
put("obj", "negative.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf -3/-1 -2/-1 -1/-1\n")

# npy / npz
put("npy", "f8.npy", npy((2, 3), [0, 1, 2, 3, 4, 5]))
put("npy", "f4.npy", npy((3,), [0.5, 1.5, -2], "<f4"))
put("npy", "fortran.npy", npy((2, 2), [1, 2, 3, 4], fortran=True))
put("npy", "be.npy", npy((1, 2), [1, 2], ">f8"))
put("npy", "two.npz", npz([("a", npy((2,), [1, 2])), ("b", npy((1, 1), [3]))]))
put("npy", "one.npz", npz([("frames", npy((1, 3), [1, 2, 3]))]))

# control tables
put("controls", "c.csv", "frame,jawOpen,eyeBlinkLeft\n0,1,0\n1,0.5,1\n2,0,0\n")
put("controls", "quoted.csv", "\"jawOpen\",\"mouthSmileLeft\"\r\n0.1,0.2\r\n")
put("controls", "c.json", '{"controls": ["jawOpen", "eyeBlinkRight"], "frames": [[0.5, 1], [0, 0]], "fps": 30}')
put("controls", "ids.json", '{"controls": ["jawOpen"], "frames": [[1]], "frame_ids": [7]}')
put("controls", "c.npy", npy((2, 4), [0, 1, 0, 1, 0.5, 0.5, 0, 0]))

# expression sets (the built-ins and a small one)
for f in sorted(os.listdir(os.path.join(root, "..", "src", "expressions", "builtin"))):
    with open(os.path.join(root, "..", "src", "expressions", "builtin", f), "rb") as src:
        put("expressions", f, src.read())
put("expressions", "small.toml", '''name = "small"
[[expression]]
name = "jaw_open"
controls = { jawOpen = 1.0 }
weight = 2.0
[[expression]]
name = "blink"
controls = ["eyeBlinkLeft", "eyeBlinkRight"]
mask = "eyes"
keep = ["jawOpen"]
''')

# external tracker: answer line + controls (.npy) for 2 frames × 3 controls
ctl = npy((2, 3), [0, 0.5, 1, 1, 0.25, 0])
put("external", "ok.bin", b'{"ok":true}\n' + ctl)
put("external", "ok_extra.bin", b'{"ok":true,"name":"blackbox","version":1}\n' + ctl)
put("external", "err.bin", b'{"ok":false,"error":"no rig loaded"}\n')
put("external", "cmd.bin", b"/usr/bin/tracker --mode 'json lines' \"a b\" c\\ d\n" + npy((2, 3), [0] * 6, "<f4"))

# rig file and glTF, from a 4-vertex blendshape folder
with tempfile.TemporaryDirectory() as t:
    src = os.path.join(t, "src")
    os.makedirs(src)
    blink = "v 0 0 0\nv 1 0 0\nv 1 0.8 0.1\nv 0 1 0\nf 1 2 3 4\n"
    for name, text in [("neutral.obj", QUAD), ("jawOpen.obj", JAW), ("eyeBlinkLeft.obj", blink)]:
        with open(os.path.join(src, name), "w") as f:
            f.write(text)
    rig = os.path.join(t, "small.rig")
    subprocess.run([facecal, "rig", "import", src, "-o", rig], check=True, capture_output=True)
    for ext in ["glb", "gltf"]:
        out = os.path.join(t, "small." + ext)
        subprocess.run([facecal, "rig", "export", rig, "-o", out], check=True, capture_output=True)
        with open(out, "rb") as f:
            put("gltf", "small." + ext, f.read())
    with open(rig, "rb") as f:
        put("rigfile", "small.rig", f.read())
print("seeds written under", os.path.join(root, "corpus"))
