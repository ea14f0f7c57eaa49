"""The ``currents`` command: ``distance``, ``matrix``, ``nearest``, ``register``, ``atlas``, ``serve``,
``worker`` (their processes: ``serving``) and ``openapi``."""

from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path
from typing import Any

from ..domain import metric_schema as schema
from ..domain.deformation import MOMENTA_VARIABLES
from ..domain.errors import CurrentsError, NoDeviceError, ShapeError
from ..domain.metrics import GRADIENTS, MetricSpec
from .serving import cmd_serve, cmd_worker


def _metric_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("metric (api.md's metric object)")
    g.add_argument("--metric", choices=schema.METRICS, default=None, help="default: currents (measure for point sets)")
    g.add_argument("--kernel", choices=schema.KERNELS, default=None)
    g.add_argument(
        "--lengthscale",
        type=float,
        nargs="+",
        default=None,
        metavar="L",
        help="one lengthscale, or several for a multiscale kernel (their sum); default: a tenth of the "
        "shapes' median diameter (printed on stderr)",
    )
    g.add_argument("--orientation", choices=schema.ORIENTATIONS, default=None, help="varifold only")
    g.add_argument("--normal-lengthscale", type=float, default=None, help="oriented varifold only")
    g.add_argument("--normalization", choices=schema.NORMALIZATIONS, default=None, help="normal cycles of curves")
    g.add_argument("--quadrature", choices=schema.QUADRATURES, default=None, help="normal cycles of surfaces")
    g.add_argument(
        "--precision",
        choices=schema.PRECISIONS,
        default=None,
        help="default auto: single, redone in double where its error bound is too large",
    )
    g.add_argument(
        "--tolerance",
        type=float,
        default=None,
        metavar="T",
        help="gaussian kernels: skip pairs while |d^2 - exact| <= T (<S,S> + <T,T>) (default 0: every pair)",
    )
    g.add_argument(
        "--method",
        choices=schema.METHODS,
        default=None,
        help="default auto: matrices by Fourier coefficients where that is faster (gaussian kernels; "
        "docs/metrics.md), else the exact sums; distances exact unless spectral is asked for",
    )


def _spec(args, paths: list[str]) -> MetricSpec:
    """The metric of the options; without --lengthscale, the one suggested by the diameters of
    the shapes in ``paths`` (said on stderr); without --metric, currents, or measure for
    point sets."""
    if args.lengthscale is None:
        from ..domain.shapes import suggested_lengthscales

        s = suggested_lengthscales([_read(p).diameter for p in paths])
        args.lengthscale = [float(f"{s['lengthscale']:.3g}")]
        print(
            f"--lengthscale not given: {args.lengthscale[0]:g}, a tenth of the shapes' median diameter "
            f"{s['median_diameter']:.4g} (a deformation's would be a fifth: {s['deformation_lengthscale']:.3g}; "
            "docs/metrics.md, 'Choosing a lengthscale')",
            file=sys.stderr,
        )
    metric = args.metric
    if metric is None and paths and all(_read(p).kind == "points" for p in paths):
        metric = "measure"
    obj = {
        "metric": metric,
        "kernel": args.kernel,
        "orientation": args.orientation,
        "normal_lengthscale": args.normal_lengthscale,
        "normalization": args.normalization,
        "quadrature": args.quadrature,
        "precision": args.precision,
        "tolerance": args.tolerance,
        "method": args.method,
        "lengthscale": args.lengthscale[0] if len(args.lengthscale) == 1 else args.lengthscale,
    }
    return MetricSpec.parse({k: v for k, v in obj.items() if v is not None})


def _check_output(path: str, fmt: str, shape) -> None:
    """Refuse, before any work, an output file whose format cannot hold ``shape``'s kind."""
    from ..formats import writers

    if (shape.kind, fmt) in writers.NO_OUTPUT:
        raise ShapeError("unsupported-output", f"-o {path}: {writers.NO_OUTPUT[(shape.kind, fmt)]}")


@functools.cache
def _read(path: str):
    """The shape in ``path`` (read once: shapes are read-only); a read error names the file."""
    from ..formats.readers import read_shape

    try:
        return read_shape(path)
    except ShapeError as exc:
        raise ShapeError(exc.code, f"{path}: {exc}") from None


def cmd_distance(args) -> int:
    from ..compute import engine

    spec = _spec(args, [args.a, args.b])
    source, target = _read(args.a), _read(args.b)
    result = engine.squared_distance(source, target, spec, gradient=args.gradient)
    answer = result.to_dict(source=args.a, target=args.b)
    if args.plot:
        from . import plots

        if result.source_gradient is None:
            raise ShapeError("no-gradient", "--plot shows the source gradient: leave --gradient at source or both")
        plots.gradient(
            source.vertices,
            source.elements,
            result.source_gradient[:, : source.dim],
            path=args.plot,
            target=(target.vertices, target.elements),
            views=3,
        )
    text = json.dumps(answer, indent=args.indent)
    if args.output:
        with open(args.output, "w") as fh:
            fh.write(text + "\n")
    elif args.json or not sys.stdout.isatty():
        print(text)
    else:
        print(_distance_summary(answer, result))
    return 0


def _distance_summary(answer: dict[str, Any], result: Any) -> str:
    """A few lines for a terminal: d^2 with its bound, and each gradient's size (the whole
    answer, gradients included, is ``--json`` or ``-o``)."""
    import numpy as np

    lines = [
        f"squared distance {answer['squared_distance']:.10g} (error bound {answer['error_bound']:.3g}, "
        f"{answer['precision_used']})",
        f"distance         {answer['distance']:.10g}",
    ]
    for side in ("source", "target"):
        g = getattr(result, f"{side}_gradient")
        if g is not None:
            norms = np.linalg.norm(g, axis=1)
            lines.append(f"{side} gradient  {g.shape[0]} x {g.shape[1]}, largest row norm {norms.max():.4g}")
    lines.append("(--json or -o FILE for the whole answer, gradients included)")
    return "\n".join(lines)


class _Lines:
    """A stream for tqdm that turns its in-place updates into one line each (batch logs)."""

    def __init__(self, stream):
        self.stream = stream

    def write(self, text: str) -> None:
        text = text.strip("\r\n")
        if text:
            self.stream.write(text + "\n")

    def flush(self) -> None:
        self.stream.flush()


class Progress:
    """``progress(done, total)`` as a tqdm bar with rate and ETA on stderr: in place on a
    terminal, a line every ``interval`` seconds otherwise."""

    def __init__(self, unit: str = "pair", interval: float = 10.0, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.unit, self.interval = unit, interval
        self.bar: Any = None  # a tqdm bar, made on the first call

    def __call__(self, done: int, total: int) -> None:
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(
                total=total,
                unit=self.unit,
                file=self.stream if self.tty else _Lines(self.stream),
                mininterval=0.1 if self.tty else self.interval,
                ascii=not self.tty,
                dynamic_ncols=self.tty,
            )
        self.bar.update(done - self.bar.n)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def cmd_matrix(args) -> int:
    from ..compute.device import default_device
    from ..compute.matrix import solve_matrix
    from ..domain.results import RESULT_FORMATS, LabelledMatrix

    spec = _spec(args, args.files)
    out = args.output
    fmt = (out.rsplit(".", 1)[-1].lower() if "." in out else "") if out else "csv"
    if fmt not in RESULT_FORMATS:
        print(f"currents matrix: -o must name a {', '.join('.' + f for f in RESULT_FORMATS)} file", file=sys.stderr)
        return 2
    shapes = [_read(path) for path in args.files]
    progress = Progress()
    try:
        answer = solve_matrix(shapes, None, spec, default_device(), progress=progress)
    finally:
        progress.close()
    files = list(args.files)
    names = _labels(files)
    d2 = answer.squared_distances
    result = LabelledMatrix(
        d2,
        answer.error_bounds,
        files,
        files,
        names,
        names,
        spec.to_dict(),
        False,
        answer.method,
        answer.error_estimates,
    )
    if args.plot or args.embedding:
        from . import plots

        if args.plot:
            plots.heatmap(d2, names, path=args.plot)
        if args.embedding:
            _, _, stress = plots.embedding(d2, names, path=args.embedding)
            print(f"embedding: classical MDS, stress {stress:.3f}", file=sys.stderr)
    if out is None:
        sys.stdout.write(result.encode("csv").decode())
        return 0
    with open(out, "wb") as fh:
        fh.write(result.encode(fmt))
    print(f"wrote {out}: {len(shapes)} x {len(shapes)} squared distances", file=sys.stderr)
    return 0


def _labels(files: list[str]) -> list[str]:
    """Each file's label: its name, or its path where two files share a name."""
    names = [Path(f).name for f in files]
    return [n if names.count(n) == 1 else f for n, f in zip(names, files)]


def _deformation(args, **more) -> dict:
    """The deformation object of the deformation options (register, atlas)."""
    out = {
        "lengthscale": args.deformation_lengthscale,
        "time_points": args.time_points,
        "freeze_control_points": args.freeze_control_points,
        **more,
    }
    if args.spacing is not None:
        out["spacing"] = args.spacing
    return out


def _iterations(args, with_data_term: bool):
    """(bar, progress): an optimiser's progress callback drawing its iterations and J (and
    D) on a bar of --max-iterations; close the bar after."""
    bar = Progress(unit="iteration", interval=args.log_interval)

    def progress(record):
        bar(record["iteration"], args.max_iterations)
        if bar.bar is not None:
            shown = {"J": f"{record['J']:.5g}"}
            if with_data_term:
                shown["D"] = f"{record['data_term']:.4g}"
            bar.bar.set_postfix(**shown, refresh=False)

    return bar, progress


def cmd_register(args) -> int:
    from ..compute.device import default_device
    from ..compute.registration import register
    from ..domain.shapes import with_vertices
    from ..formats import writers
    from ..formats.readers import format_from_name, read_shape

    source_paths = ([args.source] if args.source else []) + list(args.sources)
    target_paths = ([args.target] if args.target else []) + list(args.targets)
    spec = _spec(args, source_paths + target_paths)
    if not source_paths or len(source_paths) != len(target_paths):
        raise ShapeError(
            "bad-registration",
            f"{len(source_paths)} sources and {len(target_paths)} targets: give SOURCE TARGET, or pairs of "
            "--source and --target (object k onto object k)",
        )
    several = len(source_paths) > 1
    outputs = list(args.output or [])
    if outputs and len(outputs) != len(source_paths):
        raise ShapeError(
            "bad-registration", f"{len(outputs)} outputs for {len(source_paths)} objects: give one -o an object"
        )
    if len(args.noise_std) not in (1, len(source_paths)):
        raise ShapeError(
            "bad-registration", f"{len(args.noise_std)} --noise-std values for {len(source_paths)} objects"
        )
    formats = []
    for out in outputs:
        fmt = format_from_name(out)
        if fmt not in writers.GEOMETRY_FORMATS:
            raise ShapeError("unknown-format", f"-o {out}: write .{' or .'.join(writers.GEOMETRY_FORMATS)}")
        formats.append(fmt)
    sources, targets = [read_shape(f) for f in source_paths], [read_shape(f) for f in target_paths]
    for out, fmt, source in zip(outputs, formats, sources):
        _check_output(out, fmt, source)
    deformation = _deformation(args, momenta_variables=args.momenta_variables)
    bar, progress = _iterations(args, with_data_term=True)

    try:
        result = register(
            sources if several else sources[0],
            targets if several else targets[0],
            spec,
            deformation,
            args.noise_std if len(args.noise_std) > 1 else args.noise_std[0],
            args.max_iterations,
            args.stop_tolerance,
            default_device(),
            progress,
        )
    finally:
        bar.close()
    summary = {
        k: v
        for k, v in result.to_dict().items()
        if k in ("J", "data_term", "data_terms", "regularity", "iterations", "evaluations", "converged", "elapsed_s")
    }
    deformed = result.deformed_vertices if isinstance(result.deformed_vertices, list) else [result.deformed_vertices]
    for out, fmt, source, vertices in zip(outputs, formats, sources, deformed):
        data, _ = writers.write(with_vertices(source, vertices, source.name), fmt)
        Path(out).write_bytes(data)
    if outputs:
        summary["output"] = outputs if several else outputs[0]
    if args.json:
        Path(args.json).write_text(json.dumps(result.to_dict()) + "\n")
    if args.plot:
        from . import plots

        plots.overlay(
            [s.vertices for s in sources],
            [t.vertices for t in targets],
            deformed,
            [s.elements for s in sources],
            [t.elements for t in targets],
            path=args.plot,
            title=f"{Path(source_paths[0]).name} onto {Path(target_paths[0]).name}: J {result.J:.4g} "
            f"after {result.iterations} iterations",
        )
        summary["plot"] = args.plot
    print(json.dumps(summary))
    return 0


def cmd_atlas(args) -> int:
    from ..compute.atlas import build_atlas, medoid_subject
    from ..compute.device import default_device
    from ..domain.shapes import with_vertices
    from ..formats import writers
    from ..formats.readers import format_from_name

    spec = _spec(args, args.files)
    fmt = None
    if args.output:
        fmt = format_from_name(args.output)
        if fmt not in writers.GEOMETRY_FORMATS:
            raise ShapeError("unknown-format", f"-o {args.output}: write .{' or .'.join(writers.GEOMETRY_FORMATS)}")
    subjects = [_read(path) for path in args.files]
    if fmt is not None:
        _check_output(args.output, fmt, subjects[0])
    device = default_device()
    if args.template == "medoid":
        if len(subjects) < 2:
            raise ShapeError("bad-atlas", 'a "medoid" template needs at least two subjects: give --template FILE')
        chosen = medoid_subject([[s] for s in subjects], [spec], [args.noise_std], device)
        template, template_name = subjects[chosen], args.files[chosen]
        print(f"template: the medoid, {template_name}", file=sys.stderr)
    else:
        template, template_name = _read(args.template), args.template
    deformation = _deformation(args)
    bar, progress = _iterations(args, with_data_term=False)

    try:
        result = build_atlas(
            template,
            subjects,
            spec,
            deformation,
            args.noise_std,
            device,
            args.max_iterations,
            args.stop_tolerance,
            args.freeze_template,
            args.template_gradient,
            orient_template=args.orient_template,
            progress=progress,
        )
    finally:
        bar.close()
    answer = result.to_dict(several=False)
    summary = {
        k: answer[k] for k in ("J", "data_term", "regularity", "iterations", "converged", "elapsed_s", "orientation")
    }
    summary["template"] = template_name
    summary["explained_variance"] = answer["statistics"]["explained_variance"][:5]
    if args.output and fmt is not None:
        data, _ = writers.write(with_vertices(template, result.template[0], template.name), fmt)
        Path(args.output).write_bytes(data)
        summary["output"] = args.output
    if args.json:
        Path(args.json).write_text(json.dumps({"subject_files": list(args.files), **answer}) + "\n")
    if args.plot:
        from . import plots

        plots.atlas(
            result.template,
            result.elements,
            result.deformed,
            answer["statistics"],
            [Path(f).name for f in args.files],
            path=args.plot,
        )
    print(json.dumps(summary))
    return 0


def cmd_openapi(args) -> int:
    from ..app import create_app

    text = json.dumps(create_app().openapi(), indent=2, sort_keys=True) + "\n"
    if args.output:
        with open(args.output, "w") as fh:
            fh.write(text)
    else:
        sys.stdout.write(text)
    return 0


def cmd_nearest(args) -> int:
    """The ``-k`` shape files nearest to ``shape`` among ``files``, ascending, as JSON lines
    (one a neighbour) or one JSON document with ``-o``."""
    from ..compute.device import default_device
    from ..compute.matrix import solve_matrix

    spec = _spec(args, [args.shape, *args.files])
    query = _read(args.shape)
    others = [f for f in dict.fromkeys(args.files) if Path(f).resolve() != Path(args.shape).resolve()]
    if not others:
        raise ShapeError("empty-query", "there is no other shape file to compare with")
    shapes = [_read(f) for f in others]
    answer = solve_matrix([query], shapes, spec, default_device())
    d2 = answer.squared_distances[0]
    order = sorted(range(len(others)), key=lambda j: (d2[j], others[j]))[: args.k]
    results = [
        {
            "file": others[j],
            "squared_distance": float(d2[j]),
            "error_bound": float(answer.error_bounds[0, j]),
            "error_estimate": None if answer.error_estimates is None else float(answer.error_estimates[0, j]),
        }
        for j in order
    ]
    body = {"shape": args.shape, "metric": spec.to_dict(), "method": answer.method, "results": results}
    if args.output:
        Path(args.output).write_text(json.dumps(body, indent=1) + "\n")
        print(f"wrote {args.output}: the {len(results)} nearest of {len(others)}", file=sys.stderr)
    else:
        for row in results:
            print(json.dumps(row))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="currents", description="Kernel shape distances on OpenCL.")
    sub = parser.add_subparsers(dest="command", required=True)

    d = sub.add_parser("distance", help="squared distance and gradients between two shape files, as JSON")
    d.add_argument("a", help="source shape file (ply, obj, stl, off, glb, vtk, json)")
    d.add_argument("b", help="target shape file")
    _metric_options(d)
    d.add_argument("--gradient", choices=GRADIENTS, default="source")
    d.add_argument("--indent", type=int, default=None, help="pretty-print the JSON")
    d.add_argument("-o", "--output", help="write the JSON here instead of stdout")
    d.add_argument(
        "--json", action="store_true", help="the whole JSON on stdout even on a terminal (default there: a summary)"
    )
    d.add_argument("--plot", help="PNG of the source coloured by the norm of its d^2 gradient")
    d.set_defaults(func=cmd_distance)

    m = sub.add_parser("matrix", help="the squared-distance matrix of shape files (.json, .npy, .npz or .csv)")
    m.add_argument("files", nargs="+", help="shape files (one kind and dimension)")
    _metric_options(m)
    m.add_argument("--plot", help="PNG heatmap of the matrix (rows clustered)")
    m.add_argument("--embedding", help="PNG of a 2D classical MDS embedding of the shapes")
    m.add_argument(
        "-o",
        "--output",
        help="OUT.json, OUT.npy, OUT.npz (with ids and labels) or OUT.csv (header row, label column); "
        "default: CSV on stdout",
    )
    m.set_defaults(func=cmd_matrix)

    q = sub.add_parser("nearest", help="the shape files nearest to one, ascending (JSON lines, or -o FILE.json)")
    q.add_argument("shape", help="the shape file whose nearest are asked for")
    q.add_argument("files", nargs="+", help="the shape files to search (the shape itself left out)")
    _metric_options(q)
    q.add_argument("-k", type=int, default=10, help="how many (default 10)")
    q.add_argument("-o", "--output", help="one JSON document here instead of JSON lines on stdout")
    q.set_defaults(func=cmd_nearest)

    r = sub.add_parser(
        "register",
        help="deform a shape file onto another (LDDMM), the deformed shape to a file; several objects "
        "(--source A --target B, repeated) are moved by one deformation",
    )
    r.add_argument("source", nargs="?", help="shape file to deform")
    r.add_argument("target", nargs="?", help="shape file to match")
    r.add_argument(
        "--source", dest="sources", action="append", default=[], metavar="FILE", help="an object to deform (repeat)"
    )
    r.add_argument(
        "--target", dest="targets", action="append", default=[], metavar="FILE", help="its target (as many as --source)"
    )
    _metric_options(r)
    g = r.add_argument_group("deformation")
    g.add_argument(
        "--deformation-lengthscale",
        type=float,
        required=True,
        metavar="L_V",
        help="of K(x, y) = exp(-|x - y|^2 / (2 L_V^2)) (Deformetrica's kernel width / sqrt(2))",
    )
    g.add_argument("--spacing", type=float, default=None, help="of the control points' grid (default sqrt(2) L_V)")
    g.add_argument("--time-points", type=int, default=20)
    g.add_argument("--freeze-control-points", action="store_true")
    g.add_argument(
        "--momenta-variables",
        choices=list(MOMENTA_VARIABLES),
        default="momenta",
        help="what L-BFGS-B works on (docs/registration.md: whitened often needs fewer iterations)",
    )
    g.add_argument(
        "--noise-std",
        type=float,
        nargs="+",
        default=[1.0],
        help="sigma of J = D / sigma^2 + p'Kp (several objects: one for all, or one an object)",
    )
    g.add_argument("--max-iterations", type=int, default=100)
    g.add_argument(
        "--stop-tolerance",
        type=float,
        default=1e-4,
        help="stop when J decreases by less than this, relatively (default 1e-4)",
    )
    r.add_argument(
        "-o",
        "--output",
        action="append",
        help="the deformed source: OUT.vtk, OUT.ply or OUT.json (several objects: one -o an object, in order)",
    )
    r.add_argument("--json", help="the whole result (control points, momenta, history) as JSON here")
    r.add_argument("--plot", help="PNG: each object's source, target and deformed source overlaid")
    r.add_argument("--log-interval", type=float, default=10.0, help="seconds between progress lines off a terminal")
    r.set_defaults(func=cmd_register)

    a = sub.add_parser(
        "atlas",
        help="the deterministic atlas of shape files (a template and one deformation a subject), the template to a "
        "file, its modes and a picture",
    )
    a.add_argument("files", nargs="+", help="the subjects' shape files (one kind and dimension)")
    a.add_argument("--template", default="medoid", help='the starting template\'s file, or "medoid" (the default)')
    _metric_options(a)
    g = a.add_argument_group("deformation")
    g.add_argument("--deformation-lengthscale", type=float, required=True, metavar="L_V")
    g.add_argument("--spacing", type=float, default=None, help="of the control points' grid (default sqrt(2) L_V)")
    g.add_argument("--time-points", type=int, default=11)
    g.add_argument("--freeze-control-points", action="store_true")
    g.add_argument("--freeze-template", action="store_true")
    g.add_argument("--template-gradient", choices=["sobolev", "plain"], default="sobolev")
    g.add_argument("--orient-template", action="store_true", help="flip a template oriented against its subjects")
    g.add_argument("--noise-std", type=float, default=1.0)
    g.add_argument("--max-iterations", type=int, default=100)
    g.add_argument("--stop-tolerance", type=float, default=1e-4)
    a.add_argument("-o", "--output", help="the template: OUT.vtk, OUT.ply or OUT.json")
    a.add_argument("--json", help="the whole result (momenta, subjects, history, modes) as JSON here")
    a.add_argument("--plot", help="PNG: explained variance, scores, the template over the deformed, mode 1")
    a.add_argument("--log-interval", type=float, default=10.0, help="seconds between progress lines off a terminal")
    a.set_defaults(func=cmd_atlas)

    s = sub.add_parser("serve", help="run the HTTP service (settings from CURRENTS_* variables)")
    s.add_argument("--host", default=None, help="default: CURRENTS_HOST or 127.0.0.1")
    s.add_argument("--port", type=int, default=None, help="default: CURRENTS_PORT or 8000")
    s.add_argument("--data-dir", default=None, help="default: CURRENTS_DATA_DIR or ./data")
    s.add_argument("--log-level", default="info")
    s.set_defaults(func=cmd_serve)

    w = sub.add_parser("worker", help="a Dask worker for matrix tiles (needs the 'cluster' extra)")
    w.add_argument("scheduler", help="the scheduler's address, e.g. tcp://10.0.0.5:8786")
    w.add_argument("--nworkers", type=int, default=1, help="worker processes (one Dask thread each)")
    w.add_argument("--name", default=None)
    w.add_argument("--host", default=None, help="address the worker listens on")
    w.set_defaults(func=cmd_worker)

    o = sub.add_parser("openapi", help="print the OpenAPI document of the HTTP API (openapi.json)")
    o.add_argument("-o", "--output", help="write it here instead of stdout")
    o.set_defaults(func=cmd_openapi)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except NoDeviceError as exc:
        print(f"currents {args.command}: {exc}", file=sys.stderr)
        return 3
    except CurrentsError as exc:  # what the user gave is wrong: one line, no traceback
        print(f"currents {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"\ncurrents {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
