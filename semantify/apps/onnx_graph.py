"""A bundle's sliders as one ONNX graph: descriptor values in, the vertices ``Bundle.vertices`` makes out.

The static sliders page (``semantify export --web``, :mod:`semantify.apps.web_export`) runs this
graph in the browser with onnxruntime-web's WebAssembly build, so the page shows the bundle's
own bodies, not a linear approximation of them. The graph is the mapper followed by the model's
coefficients -> vertices, traced by ``torch.export`` (``torch.onnx.export(dynamo=True)``):

- the model is traced inside :meth:`MorphableModel.traceable` (Anny swaps Warp's skinning kernel
  for the same products in plain torch);
- what torch cannot export to ONNX is given a traceable equivalent: ``searchsorted`` (Anny's
  phenotype interpolation) becomes a count of the breakpoints below the value, and the small
  batched ``linalg.solve_ex`` (roma's rotation fitting) becomes :func:`solve_small`;
- the web runtime runs fewer operators in float64 than onnxruntime's native build
  (:data:`WEB_FLOAT64_OPS`, measured on the vendored runtime): any other operator that gets float64
  inputs is wrapped in casts to float32 and back (only ``acos``/``cos`` in roma's closed-form
  eigenvalues, which the two inverse-iteration steps after them correct);
- large float32 constants (the blend shapes, the skinning weights) are stored as int16 with a
  scale per slice where that moves no vertex by more than :data:`COMPACT_ERROR_M`, keeping the page
  small (float16 moved Anny's vertices by 0.57 mm: too coarse).

:func:`check_graph` runs the graph with onnxruntime (the native build, on the page's
optimisation level) against ``Bundle.vertices`` before a page is written.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from semantify.errors import InputError

if TYPE_CHECKING:  # pragma: no cover
    from semantify.mapping.bundle import Bundle

INPUT = "values"
OUTPUT = "vertices"
#: what the page's vertices may differ from ``Bundle.vertices`` by, in metres
MAX_ERROR_M = 1e-4
#: a constant is stored compact (int16) only when that moves no vertex by more than this (metres)
COMPACT_ERROR_M = 2e-5
#: constants this large (elements) are tried compact
COMPACT_MIN_ELEMENTS = 1 << 16
#: operators onnxruntime-web 1.23's WebAssembly build runs on float64 tensors: each was built
#: as a one-node model and loaded by the vendored runtime (tests/test_web_page.py checks the
#: list against the runtime when Node.js is on the machine). Not among them: Acos, Asin, Atan,
#: Cos, Tan, Erf, Mean, TopK, and fused kernels (FusedMatMul) of its extended optimisations,
#: which is why the page loads graphs at the "basic" optimisation level.
WEB_FLOAT64_OPS = frozenset("""
    Abs Add ArgMax Cast CastLike Ceil Clip Concat Constant ConstantOfShape CumSum Div Einsum Equal
    Exp Expand EyeLike Flatten Floor Gather GatherElements GatherND Gemm Greater GreaterOrEqual
    Identity IsNaN Less LessOrEqual Log MatMul Max Min Mul Neg Not Pad Pow Range Reciprocal ReduceL2
    ReduceMax ReduceMean ReduceMin ReduceProd ReduceSum Relu Reshape Round Shape Sigmoid Sign Sin
    Size Slice Softmax Split Sqrt Squeeze Sub Sum Tanh Tile Transpose Trilu Unsqueeze Where
""".split())
#: slider settings :func:`check_graph` compares (besides the defaults and the range ends)
CHECK_SETTINGS = 12


@dataclass
class GraphCheck:
    """How the graph compares with ``Bundle.vertices``: the largest vertex difference (metres)
    over ``settings`` slider settings, and the graph's time per body in onnxruntime (ms)."""

    max_error_m: float
    settings: int
    milliseconds: float
    compact: list[str]


def _needs_web() -> tuple[Any, Any]:
    try:
        import onnx
        import onnxscript  # noqa: F401 - torch.onnx.export(dynamo=True) needs it
    except ImportError:
        raise InputError("the static page needs onnx and onnxscript: pip install 'semantify-3dmm[web]'") from None
    import torch

    return torch, onnx


# --------------------------------------------------------------------------------------------
# Tracing
# --------------------------------------------------------------------------------------------
#: systems this small are solved by cofactors (a handful of graph nodes), larger ones by elimination
COFACTOR_MAX = 4


def _cofactor_terms(n: int) -> tuple[np.ndarray, np.ndarray]:
    """For the adjugate of an ``n x n`` matrix: ``(n*n, (n-1)!, n-1)`` flat indices of the entries
    whose products make each entry's cofactor, and the ``(n*n, (n-1)!)`` signs of those products."""
    import itertools

    index, sign = [], []
    for i in range(n):  # adj[i, j] = (-1)^(i+j) det(A without row j and column i)
        for j in range(n):
            rows = [r for r in range(n) if r != j]
            cols = [c for c in range(n) if c != i]
            terms, signs = [], []
            for perm in itertools.permutations(range(n - 1)):
                inversions = sum(1 for x in range(len(perm)) for y in range(x + 1, len(perm)) if perm[x] > perm[y])
                terms.append([rows[k] * n + cols[perm[k]] for k in range(n - 1)])
                signs.append((-1.0) ** (i + j + inversions))
            index.append(terms)
            sign.append(signs)
    return np.asarray(index, np.int64), np.asarray(sign, np.float64)


def solve_small(a: Any, b: Any, *, left: bool = True, check_errors: bool = False, out: Any = None) -> tuple[Any, Any]:
    """``torch.linalg.solve_ex`` for a batch of small systems ``(..., n, n) x = (..., n, k)`` in
    operations every ONNX runtime has: up to :data:`COFACTOR_MAX`, ``x = adj(A) b / det(A)`` with the
    adjugate's products gathered at once (a few graph nodes for the whole batch: each node costs
    the web runtime as much as a small product); above it, Gaussian elimination with partial
    pivoting unrolled for the static ``n``. Returns ``(x, info)`` with ``info`` zero, as ``solve_ex``."""
    import torch

    if not left or out is not None:
        raise NotImplementedError("solve_small solves A x = B only")
    n = a.shape[-1]
    if 1 < n <= COFACTOR_MAX:
        index, sign = _cofactor_terms(n)
        flat = a.reshape(*a.shape[:-2], n * n)
        picked = flat[..., torch.from_numpy(index.reshape(-1))].reshape(*a.shape[:-2], n * n, *index.shape[1:])
        adjugate = (picked.prod(-1) * torch.from_numpy(sign).to(a.dtype)).sum(-1).reshape(*a.shape[:-2], n, n)
        det = (a[..., 0, :] * adjugate[..., :, 0]).sum(-1)
        return (adjugate @ b) / det[..., None, None], torch.zeros(a.shape[:-2], dtype=torch.int32, device=a.device)
    m = torch.cat([a, b], dim=-1)
    rows = torch.arange(n, device=m.device).view(*([1] * (m.dim() - 2)), n, 1)
    for k in range(n):
        pivot = m[..., k:, k].abs().argmax(dim=-1) + k  # (...)
        at = pivot[..., None, None]
        pivot_row = torch.gather(m, -2, at.expand(*pivot.shape, 1, m.shape[-1]))
        m = torch.where(rows == k, pivot_row, torch.where(rows == at, m[..., k:k + 1, :], m))
        factor = m[..., :, k:k + 1] / m[..., k:k + 1, k:k + 1]
        m = torch.where(rows > k, m - factor * m[..., k:k + 1, :], m)
    x: list[Any] = [None] * n
    for k in reversed(range(n)):
        acc = m[..., k, n:]
        for j in range(k + 1, n):
            acc = acc - m[..., k, j:j + 1] * x[j]
        x[k] = acc / m[..., k, k:k + 1]
    return torch.stack(x, dim=-2), torch.zeros(a.shape[:-2], dtype=torch.int32, device=a.device)


@contextlib.contextmanager
def _traceable_torch() -> Iterator[None]:
    """``torch.linalg.solve_ex`` replaced by :func:`solve_small` while a graph is traced."""
    import torch

    original = torch.linalg.solve_ex
    torch.linalg.solve_ex = solve_small
    try:
        yield
    finally:
        torch.linalg.solve_ex = original


def _translations(torch: Any) -> dict[Any, Any]:
    from onnxscript import opset18 as op

    def searchsorted(sorted_sequence, input, out_int32=False, right=False, side=None, sorter=None):
        # a 1-D sorted sequence: the index is the count of its entries below the value
        # (at or below for side="right")
        seq = op.Reshape(sorted_sequence, op.Constant(value_ints=[-1]))
        value = op.Unsqueeze(input, op.Constant(value_ints=[-1]))
        below = op.LessOrEqual(seq, value) if (right or side == "right") else op.Less(seq, value)
        return op.ReduceSum(op.Cast(below, to=7), op.Constant(value_ints=[-1]), keepdims=0)

    return {torch.ops.aten.searchsorted.Tensor: searchsorted}


def _module(bundle: Bundle, torch: Any) -> Any:
    model, space, network = bundle.model, bundle.space, bundle.network

    class BundleVertices(torch.nn.Module):
        """``(1, K)`` descriptor values -> ``(1, V, 3)`` vertices, as ``Bundle.vertices``."""

        def __init__(self):
            super().__init__()
            self.network = network

        def forward(self, values):
            return model.vertices(**{space: self.network(values)})

    return BundleVertices()


def trace(bundle: Bundle) -> Any:
    """The bundle's values -> vertices as an ``onnx.ModelProto`` (float32 in and out)."""
    torch, _ = _needs_web()
    module = _module(bundle, torch)
    example = torch.from_numpy(bundle.values_vector()[None].astype(np.float32))
    name = bundle.model_reference.get("name", "model")
    sink = io.StringIO()  # torch.onnx reports its steps on stdout; library code prints nothing
    try:
        with torch.no_grad(), bundle.model.traceable(), _traceable_torch(), warnings.catch_warnings(), \
                contextlib.redirect_stdout(sink), contextlib.redirect_stderr(sink):
            warnings.simplefilter("ignore")
            program = torch.onnx.export(module, (example,), dynamo=True, input_names=[INPUT], output_names=[OUTPUT],
                                        custom_translation_table=_translations(torch), optimize=True, verbose=False)
    except InputError:
        raise
    except Exception as exc:  # torch.export's many failure types: one line naming the model
        raise InputError(f"model {name!r} cannot be traced into one ONNX graph ({_reason(exc)}); "
                         "`semantify export BUNDLE --web OUT --shape-keys` writes the approximate page") from None
    return program.model_proto


def _reason(exc: Exception) -> str:
    """torch.onnx's failure in one line: its exception summary's cause (``<class 'X'>: why``), else
    its first line, without terminal colours."""
    import re

    lines = [re.sub(r"\x1b\[[0-9;]*m", "", line).strip() for line in str(exc).splitlines()]
    causes = [line.split(">: ", 1)[1] for line in lines if line.startswith("<class '") and ">: " in line]
    reason = (causes[0] if causes else next((line for line in lines if line), type(exc).__name__))
    return reason[:200].rstrip(".")


# --------------------------------------------------------------------------------------------
# Passes for the web runtime
# --------------------------------------------------------------------------------------------
def web_float64(model: Any) -> tuple[Any, dict[str, int]]:
    """Wrap every operator outside :data:`WEB_FLOAT64_OPS` that takes float64 inputs in casts to
    float32 and back; returns the model and how many nodes of each operator were wrapped."""
    import onnx
    from onnx import TensorProto, helper

    model = onnx.shape_inference.infer_shapes(model)
    graph = model.graph
    types = {v.name: v.type.tensor_type.elem_type for v in [*graph.value_info, *graph.input, *graph.output]}
    types.update({i.name: i.data_type for i in graph.initializer})
    double = TensorProto.DOUBLE
    nodes, wrapped, count = [], {}, 0
    for node in graph.node:
        if node.op_type in WEB_FLOAT64_OPS or not any(types.get(i) == double for i in node.input if i):
            nodes.append(node)
            continue
        wrapped[node.op_type] = wrapped.get(node.op_type, 0) + 1
        inputs, after = [], []
        for name in node.input:
            if name and types.get(name) == double:
                count += 1
                cast = f"{name}__float32_{count}"
                nodes.append(helper.make_node("Cast", [name], [cast], to=TensorProto.FLOAT))
                inputs.append(cast)
            else:
                inputs.append(name)
        outputs = []
        for name in node.output:
            if types.get(name) == double:
                count += 1
                cast = f"{name}__float32_{count}"
                outputs.append(cast)
                after.append(helper.make_node("Cast", [cast], [name], to=double))
            else:
                outputs.append(name)
        del node.input[:]
        node.input.extend(inputs)
        del node.output[:]
        node.output.extend(outputs)
        nodes.append(node)
        nodes.extend(after)
    del graph.node[:]
    graph.node.extend(nodes)
    del graph.value_info[:]  # stale for the wrapped nodes; the runtime infers them again
    return model, wrapped


def large_constants(model: Any) -> list[str]:
    """Names of the float32 constants of :data:`COMPACT_MIN_ELEMENTS` or more, largest first."""
    from onnx import TensorProto

    big = [i for i in model.graph.initializer
           if i.data_type == TensorProto.FLOAT and int(np.prod(i.dims)) >= COMPACT_MIN_ELEMENTS]
    return [i.name for i in sorted(big, key=lambda i: -int(np.prod(i.dims)))]


def compact_constants(model: Any, names: Sequence[str]) -> Any:
    """A copy of ``model`` whose float32 constants ``names`` are stored as int16 with one float32
    scale per slice of their first axis (``x = q * scale``, ``|q| <= 32767``) and rebuilt where
    they are read: half the bytes, and zeros stay exact zeros (skinning weights compress well)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model = onnx.ModelProto.FromString(model.SerializeToString())
    graph = model.graph
    by_name = {i.name: i for i in graph.initializer}
    rebuilt = []
    for name in names:
        init = by_name[name]
        x = numpy_helper.to_array(init).astype(np.float64)
        axes = tuple(range(1, x.ndim))
        top = np.abs(x).max(axis=axes, keepdims=True) if axes else np.abs(x)
        scale = np.where(top > 0, top / 32767.0, 1.0)
        q = np.clip(np.rint(x / scale), -32767, 32767).astype(np.int16)
        graph.initializer.remove(init)
        graph.initializer.extend([numpy_helper.from_array(q, f"{name}__int16"),
                                  numpy_helper.from_array(scale.astype(np.float32), f"{name}__scale")])
        rebuilt += [helper.make_node("Cast", [f"{name}__int16"], [f"{name}__float"], to=TensorProto.FLOAT),
                    helper.make_node("Mul", [f"{name}__float", f"{name}__scale"], [name])]
    nodes = rebuilt + list(graph.node)
    del graph.node[:]
    graph.node.extend(nodes)
    return model


# --------------------------------------------------------------------------------------------
# Checking against the bundle
# --------------------------------------------------------------------------------------------
def check_settings(bundle: Bundle, count: int = CHECK_SETTINGS, seed: int = 0) -> np.ndarray:
    """``(S, K)`` slider settings to compare on: the defaults, each slider at both range ends
    (others at their defaults), and ``count`` settings drawn uniformly in the slider box."""
    low = np.array([bundle.ranges[d][0] for d in bundle.descriptors], np.float64)
    high = np.array([bundle.ranges[d][1] for d in bundle.descriptors], np.float64)
    default = bundle.values_vector().astype(np.float64)
    rows = [default]
    for k in range(len(default)):
        for end in (low[k], high[k]):
            row = default.copy()
            row[k] = end
            rows.append(row)
    rows.extend(np.random.default_rng(seed).uniform(low, high, (count, len(default))))
    return np.asarray(rows, np.float32)


def reference_vertices(bundle: Bundle, settings: np.ndarray) -> np.ndarray:
    """``(S, V, 3)`` what ``Bundle.vertices`` gives for each row of ``settings`` (one batch)."""
    coefficients = bundle.predict_batch(np.asarray(settings, np.float32))
    return bundle.model.vertices_array(**{bundle.space: coefficients})


def graph_error(graph: bytes, settings: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """Largest vertex difference (metres) between the graph (onnxruntime, basic optimisations as
    on the page, one thread) and ``reference`` (:func:`reference_vertices`) over ``settings``;
    and the graph's milliseconds per body."""
    import time

    try:
        import onnxruntime as ort
    except ImportError:
        raise InputError("checking the static page needs onnxruntime: pip install 'semantify-3dmm[web]'") from None
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    options.intra_op_num_threads = 1
    options.log_severity_level = 3
    session = ort.InferenceSession(graph, options, providers=["CPUExecutionProvider"])
    worst, spent = 0.0, 0.0
    for row, want in zip(settings, reference, strict=True):
        start = time.perf_counter()
        got = session.run([OUTPUT], {INPUT: row[None]})[0][0]
        spent += time.perf_counter() - start
        if got.shape != want.shape:  # a model whose vertex count changed with the values: traced wrong
            raise InputError(f"the traced graph gives {got.shape[0]} vertices where the bundle's model gives "
                             f"{want.shape[0]}; `semantify export BUNDLE --web OUT --shape-keys` writes the "
                             "approximate page")
        worst = max(worst, float(np.abs(got.astype(np.float64) - want).max()))
    return worst, 1000.0 * spent / max(len(settings), 1)


def bundle_graph(bundle: Bundle, seed: int = 0) -> tuple[bytes, GraphCheck]:
    """The ONNX graph of ``bundle`` for the page and how it compares with ``Bundle.vertices``;
    :class:`InputError` when it differs by more than :data:`MAX_ERROR_M` anywhere it was checked.
    Each large constant is stored compact (:func:`compact_constants`) where that keeps the
    difference within :data:`COMPACT_ERROR_M` of the float32 graph's."""
    model, _ = web_float64(trace(bundle))
    settings = check_settings(bundle, seed=seed)
    reference = reference_vertices(bundle, settings)
    graph = model.SerializeToString()
    error, ms = graph_error(graph, settings, reference)
    budget = error + COMPACT_ERROR_M
    kept: list[str] = []
    for name in large_constants(model):
        trial = compact_constants(model, [*kept, name]).SerializeToString()
        trial_error, trial_ms = graph_error(trial, settings, reference)
        if trial_error <= budget:
            kept.append(name)
            graph, error, ms = trial, trial_error, trial_ms
    if not error <= MAX_ERROR_M:
        name = bundle.model_reference.get("name", "model")
        raise InputError(f"the ONNX graph of model {name!r} differs from the bundle's bodies by {error * 1000:.3f} mm "
                         f"(at most {MAX_ERROR_M * 1000:.1f} mm); `semantify export BUNDLE --web OUT --shape-keys` "
                         "writes the approximate page")
    return graph, GraphCheck(error, len(settings), ms, kept)
