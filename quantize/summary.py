"""The table `quantize` prints after a build: each stage's precision, backend, size,
golden tolerance and quantization method, the bundle's total, and the target's measured
backend choice. Reads the manifest only (no torch)."""
from __future__ import annotations


def summary_table(result) -> str:
    m = result.manifest
    rows = [f"{'stage':<12}{'precision':<11}{'backend':<13}{'MB':>9}{'golden atol':>13}  method"]
    for name, st in m["stages"].items():
        passes = st["quantization"].get("passes", [])
        method = (" + ".join(_method(p) for p in passes) or st["quantization"].get("method")
                  or "-")
        rows.append(f"{name:<12}{st['precision']:<11}{st.get('backend', '-'):<13}"
                    f"{result.sizes[name] / 2**20:>9.1f}"
                    f"{m['golden']['tolerance'][name]:>13.2e}  {method}")
    e = m["embeddings"]
    emb = m["files"][e["file"]]["bytes"] + (m["files"][e["scales"]["file"]]["bytes"]
                                            if "scales" in e else 0)
    total = sum(f["bytes"] for f in m["files"].values())
    q8 = e.get("format") == "Q8_0"
    rows.append(f"{'embeddings':<12}{'Q8_0' if q8 else e['dtype']:<11}{emb / 2**20:>9.1f}"
                f"{'':>13}  token table{', int8 + fp16 scales a block of 32' if q8 else ''} "
                f"(read into memory at run time)")
    rows.append(f"{'bundle':<23}{total / 2**20:>9.1f}{'':>13}  all files")
    target = m.get("target", {})
    mb = target.get("resident_mb", {})
    timed = [f"{n} onnxruntime {ms['onnxruntime']:.1f} ms {mb[n]['onnxruntime']:.0f} MB / "
             f"OpenVINO {ms['openvino']:.1f} ms {mb[n]['openvino']:.0f} MB -> "
             f"{m['stages'][n]['backend']}" for n, ms in target.get("measured_ms", {}).items()]
    if target:
        rows.append(f"target {target['name']}"
                    + (f"; measured here (one call, median; resident memory added): "
                       f"{'; '.join(timed)}" if timed else "")
                    + (f"; fixed: {', '.join(f'{k}={v}' for k, v in target['fixed'].items())}"
                       if target.get("fixed") else "")
                    + (f"; {target['note']}" if target.get("note") else "")
                    + "".join(f"; {n} kept onnxruntime: OpenVINO failed ({why})"
                              for n, why in target.get("fallbacks", {}).items()))
    return "\n".join(rows)


def _method(p: dict) -> str:
    meth = p.get("method", "?")
    if "checkpoint_weights" in p:
        return (f"{p['checkpoint_weights']} checkpoint Q4_1 blocks (exact) acc{p['accuracy_level']}"
                if p["checkpoint_weights"] else "no checkpoint blocks")
    if "block_size" in p:
        return (f"int{p['bits']} wo b{p['block_size']} {'sym' if p['symmetric'] else 'asym'} "
                f"acc{p['accuracy_level']} ({'+'.join(p['ops'])})")
    if meth.startswith("static"):
        return f"static int8 ({'+'.join(p['ops'])}, {p['calibration']['frames']} frames)"
    if meth.startswith("dynamic"):
        return f"dynamic int8 ({'+'.join(p['ops'])})"
    return meth
