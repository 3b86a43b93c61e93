"""Candidate unmodelled effects: a registry of switchable extensions of the baseline model.

Each :class:`Effect` adds one to three genes with physical bounds and a *null* value at
which it reduces exactly to the baseline model. Two kinds:

- ``"output"`` effects act on the simulated force curve (what the instrument and the
  pre-processing do to it), so they can be fitted on top of a baseline simulation without
  simulating again: ``offset``, ``sensor_filter``, ``periodic_disturbance``.
- ``"mechanical"`` effects change the particle system itself, through the simulator's
  mechanical extensions (:data:`torchcell.params.MECHANICS`, implemented in
  :mod:`torchcell.axisym` and its compiled step): ``stiffening`` (β), ``prestress``
  (p0), ``holder_compliance`` (c_h), ``relaxation`` (k_r, τ_r) and ``tip_contact``
  (r_tip). Their curve is simulated anew for every gene value, from the baseline genes the
  :class:`Curve` carries. :func:`get` refuses an effect registered without an
  implementation with that message rather than returning a stub (none is left).

Adding an effect is one entry in :data:`REGISTRY`: for an output effect one function
``apply(curve, values) -> force``, for a mechanical one the simulator columns its genes set.

Every effect's ``apply(curve, values [n, genes])`` returns the force ``[n, Q]`` (mN) at
the query deformations of ``curve`` (a :class:`Curve`: the baseline model's force on a fine
time grid of one fold, plus where to read it); :func:`evaluate` does the same for many
curves, simulating a mechanical effect's curves in one batch.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import torch

from torchcell.params import MECHANICS


@dataclass(frozen=True)
class Gene:
    """An extra gene: bounds, the null value (exact baseline), log or linear search, unit;
    ``circular`` for an angle whose bounds are one period apart (a phase)."""

    name: str
    lower: float
    upper: float
    null: float
    log: bool
    unit: str
    circular: bool = False
    # the speeds (µm/s) it acts at, where not every speed (:func:`at_speeds`); elsewhere
    # it is idle and its fitted values mean nothing
    speeds: tuple[float, ...] | None = None
    # ``(side, what the effect becomes beyond it)`` for a bound ("lower", "upper") that is
    # the edge of what the effect is, not of how large it may be: a fit ending there wants
    # something else, which criterion (e) of :func:`torchcell.diagnose.gap.judge` rejects
    edges: tuple[tuple[str, str], ...] = ()

    def decode(self, u: torch.Tensor) -> torch.Tensor:
        if self.log:
            return self.lower * (self.upper / self.lower) ** u
        return self.lower + u * (self.upper - self.lower)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`decode` (unit coordinates of values ``x``)."""
        if self.log:
            return torch.log(x / self.lower) / math.log(self.upper / self.lower)
        return (x - self.lower) / (self.upper - self.lower)

    def summary(self, values: torch.Tensor, q: float = 5.0) -> tuple[float, float, float]:
        """``(median, q-th, (100 − q)-th percentile)`` of ``values [n]`` across folds.

        A circular gene's median is the medoid: the sample with the least summed arc
        distance to the others (a linear median of phases near 0 and 2π would land near π,
        far from both). Its percentiles are of the arcs from it, so the interval may wrap
        past the bounds (``lower`` ≤ median, the ends need not be)."""
        v = torch.as_tensor(values, dtype=torch.float64).flatten()
        if not self.circular:
            lo, mid, hi = torch.quantile(v, torch.tensor([q, 50.0, 100 - q]).double() / 100)
            return float(mid), float(lo), float(hi)
        period = self.upper - self.lower
        arc = torch.remainder(v[None, :] - v[:, None] + period / 2, period) - period / 2
        medoid = v[arc.abs().sum(1).argmin()]
        spread = torch.remainder(v - medoid + period / 2, period) - period / 2
        lo, hi = torch.quantile(spread, torch.tensor([q, 100 - q]).double() / 100)
        return float(medoid), float(medoid + lo), float(medoid + hi)


@dataclass(frozen=True, eq=False)
class Curve:
    """One fold's baseline force ``force_mN [T]`` at times ``t_s [T]`` (uniform, from 0)
    for pipette ``speed`` (µm/s), read at ``query_d [Q]`` (µm). An output transform may
    also be handed ``force_mN [n, T]``, one curve per row of its gene values (the rows of
    one fold, :func:`evaluate`).

    For mechanical effects it also carries the baseline ``genes [7]`` that made it, its
    ``fold`` and ``simulate(params [n, 13], fold [n], t_s) -> force_mN [n, T]`` (the fold's
    speed, mesh and step); ``table`` optionally holds a mechanical effect's curves
    tabulated over its gene (:func:`tabulate`)."""

    speed: float
    t_s: torch.Tensor
    force_mN: torch.Tensor
    query_d: torch.Tensor
    genes: torch.Tensor | None = None
    fold: int = -1
    simulate: Callable | None = None
    table: tuple | None = None

    @property
    def query_t(self) -> torch.Tensor:
        return self.query_d / self.speed

    def reading(self, force_mN: torch.Tensor, query_d=None) -> Curve:
        """This curve with another force ``[T]`` or ``[n, T]`` (and query points)."""
        query = self.query_d if query_d is None else query_d
        return replace(self, force_mN=force_mN, query_d=query, table=None)


def _interp(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor, left: float | None = None):
    """Linear interpolation of ``fp [n, T]`` (or ``[T]``) sampled at increasing ``xp [T]``,
    at ``x [n, Q]``; clamped at the ends, or ``left`` below ``xp[0]``."""
    fp = fp.expand(x.shape[0], -1) if fp.ndim == 1 else fp
    idx = torch.searchsorted(xp, x.clamp(xp[0], xp[-1]).contiguous()).clamp(1, len(xp) - 1)
    x0, x1 = xp[idx - 1], xp[idx]
    w = ((x.clamp(xp[0], xp[-1]) - x0) / (x1 - x0)).clamp(0, 1)
    y = torch.gather(fp, 1, idx - 1) * (1 - w) + torch.gather(fp, 1, idx) * w
    if left is not None:
        y = torch.where(x < xp[0], torch.full_like(y, left), y)
    return y


def _offset(curve: Curve, values: torch.Tensor) -> torch.Tensor:
    """Touch-point error: the model's curve shifted by ``d0`` along deformation (zero force
    before the shifted contact) plus a force offset ``F0``."""
    d0, f0 = values[:, :1], values[:, 1:2]
    d_model = curve.t_s * curve.speed
    q = curve.query_d[None, :] - d0
    return _interp(q, d_model, curve.force_mN, left=0.0) + f0


def _sensor_filter(curve: Curve, values: torch.Tensor) -> torch.Tensor:
    """A first-order low-pass ``τ y' = x − y`` of the simulated force (the load cell's 20 Hz
    filter and the acquisition chain), stepped exactly for an input linear between the
    fine samples; ``τ = 0`` is the identity.

    The exact step is the recursion ``y_k = α y_{k−1} + u_k`` with ``α = exp(−h/τ)`` and
    ``u_k = x_k − α x_{k−1} − (1 − α) τ (x_k − x_{k−1}) / h`` (``u_0 = x_0``), so
    ``y = u ∗ α^m``: evaluated as one causal convolution by FFT, not a loop over samples.
    ``u`` is linear in three series of the curve alone (``x``, ``x`` a sample later, its
    slope), so their spectra are taken once per curve, not once per row of ``values``, and
    the spectrum of ``α^m`` (``m < T``, zero-padded to ``2T``) is the geometric sum's
    closed form ``(1 − α^T (−1)^j) / (1 − α e^{−iπj/T})``: one inverse FFT per row.
    """
    tau = values[:, :1]
    h = float(curve.t_s[1] - curve.t_s[0])
    x = curve.force_mN if curve.force_mN.ndim == 2 else curve.force_mN[None, :]  # [1 or n, T]
    # A failed simulation is NaN from some sample on; the filter is causal, so the samples
    # before stay exact (the FFT would spread a NaN over the whole curve).
    bad = ~torch.isfinite(x)
    x = torch.where(bad, 0.0, x)
    n_t = x.shape[1]
    zero = torch.zeros_like(x[:, :1])
    before = torch.cat([zero, x[:, :-1]], 1)  # x_{k−1} (u_0 = x_0)
    slope = torch.cat([zero, torch.diff(x, dim=1) / h], 1)
    size = 2 * n_t
    spectra = torch.fft.rfft(torch.stack([x, before, slope], 1), size)  # [1 or n, 3, T + 1]
    alpha = torch.exp(-h / tau.clamp_min(1e-300))  # [n, 1]; 0 where tau = 0
    weights = torch.cat([torch.ones_like(alpha), -alpha, -(1 - alpha) * tau], 1)  # [n, 3]
    u_hat = (weights.to(spectra.dtype)[:, None, :] @ spectra)[:, 0]  # [n, T + 1]
    # The kernel's spectrum in real arithmetic: 1 / (p + i q) = (p − i q) / (p² + q²).
    angle = math.pi * torch.arange(n_t + 1, dtype=x.dtype, device=x.device) / n_t
    p, q = 1.0 - alpha * torch.cos(angle), alpha * torch.sin(angle)
    sign = 1.0 - 2.0 * (torch.arange(n_t + 1, device=x.device) % 2)  # (−1)^j
    gain = (1.0 - alpha**n_t * sign) / (p * p + q * q)
    kernel_hat = torch.complex(gain * p, -gain * q)
    filtered = torch.fft.irfft(u_hat * kernel_hat, size)[:, :n_t]
    filtered = torch.where(bad.cumsum(1) > 0, math.nan, filtered).expand(len(tau), -1)
    return _interp(curve.query_t[None, :].expand(len(tau), -1), curve.t_s, filtered)


def _periodic(curve: Curve, values: torch.Tensor) -> torch.Tensor:
    """A disturbance ``A sin(2π f t + φ)`` at a fixed temporal frequency (stage or sensor)."""
    amp, freq, phase = values[:, :1], values[:, 1:2], values[:, 2:3]
    t = curve.query_t[None, :]
    base = _interp(t.expand(len(values), -1), curve.t_s, curve.force_mN)
    return base + amp * torch.sin(2 * math.pi * freq * t + phase)


def _read(curve: Curve, values: torch.Tensor) -> torch.Tensor:
    """``curve``'s force at its query points, once per row of ``values [n, g]``."""
    return _interp(curve.query_t[None, :].expand(len(values), -1), curve.t_s, curve.force_mN)


@dataclass(frozen=True)
class Effect:
    """A candidate effect: ``kind`` "output" (``post`` transforms the simulated curve) or
    "mechanical" (``columns``: the :data:`torchcell.params.MECHANICS` columns its genes set
    in the simulation, in gene order; a composed effect may also have a ``post``).
    ``origin``: "setup" (the instrument, the pipettes, the recording: it may differ from one
    recording session to another, so between speeds recorded apart) or "embryo" (its
    mechanics, which do not depend on the session); a composed effect's is its second
    part's, the one it adds to the model its first part has already made at every speed."""

    name: str
    kind: str
    description: str
    genes: tuple[Gene, ...]
    post: Callable | None = None
    # How its residual signature (criterion (c), torchcell/diagnose/gap.py) is measured:
    # "binned" along deformation, or "spectral" at the effect's frequency gene "f".
    signature: str = "binned"
    columns: tuple = field(default=())  # per gene: its MECHANICS column, or None
    origin: str = "embryo"

    @property
    def implemented(self) -> bool:
        return self.post is not None or any(c is not None for c in self.columns)

    def mechanics(self, values: torch.Tensor, speeds=None) -> torch.Tensor:
        """The simulator's extension columns ``[n, len(MECHANICS)]`` of gene values
        ``values [n, g]`` (zero, the null, where no gene sets them); ``speeds [n]``: each
        row's pipette speed (µm/s), where a gene acts at some speeds only
        (:func:`at_speeds`): at the others it sets its null."""
        out = torch.zeros(len(values), len(MECHANICS), dtype=torch.float64)
        for i, (gene, column) in enumerate(zip(self.genes, self.columns, strict=True)):
            if column is None:
                continue
            value = values[:, i].double()
            if gene.speeds is not None:
                if speeds is None:
                    raise ValueError(
                        f"{self.name!r}: gene {gene.name!r} acts at "
                        f"{speeds_text(gene.speeds)} µm/s only; its rows' speeds are needed"
                    )
                value = torch.where(acts_at(speeds, gene.speeds), value, gene.null)
            out[:, MECHANICS.index(column)] += value
        return out

    def apply(self, curve: Curve, values: torch.Tensor) -> torch.Tensor:
        """The force ``[n, Q]`` (mN) at ``curve``'s query points with gene values ``values``."""
        return evaluate(self, [curve] * len(values), values)

    def decode(self, u: torch.Tensor) -> torch.Tensor:
        """Gene values ``[n, genes]`` from unit coordinates ``u [n, genes]``."""
        return torch.stack([g.decode(u[:, i]) for i, g in enumerate(self.genes)], 1)

    def encode(self, values: torch.Tensor) -> torch.Tensor:
        """Unit coordinates ``[n, genes]`` of gene values ``values [n, genes]``."""
        return torch.stack([g.encode(values[:, i]) for i, g in enumerate(self.genes)], 1)

    def median(self, values: torch.Tensor) -> torch.Tensor:
        """The median of effect genes ``values [n, genes]`` across folds ``[genes]``
        (circular genes: :meth:`Gene.summary`)."""
        summaries = [g.summary(values[:, i])[0] for i, g in enumerate(self.genes)]
        return torch.tensor(summaries, dtype=torch.float64)

    def null(self, n: int = 1, dtype=torch.float64) -> torch.Tensor:
        return torch.tensor([[g.null for g in self.genes]] * n, dtype=dtype)


REGISTRY: dict[str, Effect] = {
    e.name: e
    for e in [
        Effect(
            "offset",
            "output",
            "touch-point error: the deformation axis shifted by d0 and a force offset F0",
            (
                Gene("d0", -30.0, 30.0, 0.0, False, "µm"),
                Gene("F0", -0.1, 0.1, 0.0, False, "mN"),
            ),
            _offset,
            columns=(None, None),
            origin="setup",
        ),
        Effect(
            "sensor_filter",
            "output",
            "first-order low-pass of time constant tau on the simulated force (20 Hz load "
            "cell: tau = 8 ms)",
            (Gene("tau", 0.0, 0.5, 0.0, False, "s"),),
            _sensor_filter,
            columns=(None,),
            origin="setup",
        ),
        Effect(
            "periodic_disturbance",
            "output",
            "a disturbance A sin(2π f t + φ) at a fixed temporal frequency",
            (
                Gene("A", 0.0, 0.1, 0.0, False, "mN"),
                # 0.5 Hz: two periods over the shortest curves (4 s at 120 µm/s); 6 Hz:
                # under the Nyquist frequency of the records' 70-80 ms samples.
                Gene(
                    "f",
                    0.5,
                    6.0,
                    1.0,
                    True,
                    "Hz",
                    edges=(
                        (
                            "lower",
                            "slower, a sine makes under two periods over a 4 s curve: a "
                            "slow trend, not a periodic disturbance",
                        ),
                        (
                            "upper",
                            "faster, a sine nears the Nyquist frequency of 80 ms samples "
                            "(6.25 Hz), where it aliases to a slower one",
                        ),
                    ),
                ),
                Gene("phi", 0.0, 2 * math.pi, 0.0, False, "rad", circular=True),
            ),
            _periodic,
            signature="spectral",
            columns=(None, None, None),
            origin="setup",
        ),
        Effect(
            "stiffening",
            "mechanical",
            "strain-stiffening membrane links: tension k1 (l − L)(1 + beta strain²)",
            # Cell membranes and the chorion stiffen several-fold at strains of 20–30 %:
            # beta = 100 makes a link 5 times stiffer at 20 %.
            (Gene("beta", 0.0, 100.0, 0.0, False, "–"),),
            columns=("beta",),
        ),
        Effect(
            "prestress",
            "mechanical",
            "membrane tension at rest balanced by an internal pressure p0 (the links' "
            "pretension in the pattern that keeps the sphere in equilibrium)",
            # 0 to 2 kPa; Laplace's tension p0 R / 2 is then up to 0.35 mN/m at R = 350 µm.
            (Gene("p0", 0.0, 2e-3, 0.0, False, "µN/µm² (MPa)"),),
            columns=("p0",),
        ),
        Effect(
            "relaxation",
            "mechanical",
            "standard linear solid on the membrane links: a Maxwell arm (spring k_r, "
            "relaxation time tau_r) beside every link's spring",
            # k_r up to 1 µN/µm, 100 times the real fits' k1 (0.001-0.01): a link whose
            # stiffness to a fast stretch relaxes to a hundredth (cells relax several-fold).
            # tau_r spans 0.05-10 s around the 2.5-4.5 s of an indentation; at k_r = 0 it
            # is idle, so its null (1 s) is arbitrary.
            (
                Gene("k_r", 0.0, 1.0, 0.0, False, "µN/µm"),
                Gene(
                    "tau_r",
                    0.05,
                    10.0,
                    1.0,
                    True,
                    "s",
                    edges=(
                        (
                            "lower",
                            "faster, the arm relaxes within a sample: a dashpot k_r tau_r "
                            "beside the link, as the baseline's b1",
                        ),
                        (
                            "upper",
                            "slower, the arm hardly relaxes over a 4-5.5 s curve: a spring "
                            "k_r beside the link, as the baseline's k1",
                        ),
                    ),
                ),
            ),
            columns=("k_r", "tau_r"),
        ),
        Effect(
            "holder_compliance",
            "mechanical",
            "the holding pipette as a spring of compliance c_h in series with the cell",
            # 0 (rigid) up to 0.1 µm/µN, a holder that gives 100 µm at 1 mN (10 N/m).
            (Gene("c_h", 0.0, 0.1, 0.0, False, "µm/µN"),),
            columns=("c_h",),
            origin="setup",
        ),
        Effect(
            "tip_contact",
            "mechanical",
            "the pipette's body, a frictionless cylinder of radius r_tip above its tip, "
            "keeps the membrane that closes in over the point load off the axis",
            # 15 µm for the 30 µm tip; up to 60 µm for a tapered shank, 300 µm up.
            (Gene("r_tip", 0.0, 60.0, 0.0, False, "µm"),),
            columns=("r_tip",),
            origin="setup",
        ),
    ]
}


def with_null_rest(effect: Effect, leading: torch.Tensor) -> torch.Tensor:
    """Genes ``[n, g]`` of ``effect`` whose first columns are ``leading [n, g0]`` and the
    rest at their null (a composed effect with its first part fitted, its second off)."""
    return torch.cat([leading, effect.null(len(leading))[:, leading.shape[1] :]], 1)


def compose(first: Effect, second: Effect) -> Effect:
    """Both effects at once (``first``'s genes, then ``second``'s): their mechanical parts in
    one simulation, then ``first``'s output transform, then ``second``'s on the curve it
    made. At ``second``'s null it is ``first``; at both nulls the baseline. Its name is
    ``"first+second"``; it is mechanical if either part is."""
    n_first = len(first.genes)
    posts = [(e.post, sl) for e, sl in ((first, slice(0, n_first)), (second, slice(n_first, None)))]
    posts = [(f, sl) for f, sl in posts if f is not None]

    def post(curve: Curve, values: torch.Tensor) -> torch.Tensor:
        (f, sl), rest = posts[0], posts[1:]
        if not rest:
            return f(curve, values[:, sl])
        made = f(curve.reading(curve.force_mN, curve.t_s * curve.speed), values[:, sl])
        g, sl2 = rest[0]
        return g(curve.reading(made), values[:, sl2])  # made: [n, T], a curve per row

    kind = "mechanical" if "mechanical" in (first.kind, second.kind) else "output"
    return Effect(
        f"{first.name}+{second.name}",
        kind,
        f"{first.description}; then {second.description}",
        first.genes + second.genes,
        post if posts else None,
        signature=second.signature,
        columns=first.columns + second.columns,
        origin=second.origin,
    )


def at_speeds(effect: Effect, speeds) -> Effect:
    """``effect`` acting at pipette ``speeds`` (µm/s) only, the baseline at the others: an
    effect of the setup accepted at some speeds only (:func:`torchcell.diagnose.gap.judge`),
    as the model a later round builds on. Its name is ``"name@120"`` (speeds joined by
    ``/``); its genes record the speeds (:attr:`Gene.speeds`), so that their fitted values
    are summarised over those speeds' folds only. A mechanical one sets its extension
    columns at its null in the other speeds' rows (:meth:`Effect.mechanics`)."""
    speeds = tuple(sorted(float(s) for s in speeds))
    if not effect.implemented:
        raise ValueError(f"at_speeds: {effect.name!r} is not implemented")
    if not speeds:
        raise ValueError(f"at_speeds: no speeds given for {effect.name!r}")
    post = effect.post

    def acting(curve: Curve, values: torch.Tensor) -> torch.Tensor:
        if acts_at(curve.speed, speeds):
            return post(curve, values)
        return _read(curve, values)

    return replace(
        effect,
        name=f"{effect.name}@{'/'.join(f'{s:g}' for s in speeds)}",
        description=f"{effect.description}, at {speeds_text(speeds)} µm/s only",
        genes=tuple(replace(g, speeds=speeds) for g in effect.genes),
        post=None if post is None else acting,
    )


def acts_at(speed, speeds) -> torch.Tensor:
    """Whether a gene or effect acting at ``speeds`` (µm/s) acts at ``speed``: a pipette
    speed, or one per row ``[n]`` (a bool tensor of that shape)."""
    rows = torch.as_tensor(speed, dtype=torch.float64)[..., None]
    at = torch.tensor(speeds, dtype=torch.float64)
    return torch.isclose(rows, at, rtol=1e-9, atol=0.0).any(-1)


def speeds_text(speeds) -> str:
    """``"100, 120"``: pipette speeds (µm/s) as the reports name them."""
    return ", ".join(f"{s:g}" for s in speeds)


def evaluate(effect: Effect, curves: list[Curve], values: torch.Tensor) -> torch.Tensor:
    """``[n, Q]``: ``effect`` with gene values ``values [n, g]`` on ``curves`` (one per row,
    sharing their query points' count). A mechanical effect's curves are simulated in one
    batch from each curve's baseline genes (or read from its :func:`tabulate` table); then
    the output transform, if any, acts on the rows of each curve at once."""
    return evaluate_together([(effect, curves, values)])[0]


def evaluate_together(jobs) -> list[torch.Tensor]:
    """:func:`evaluate` of several ``(effect, curves, values)`` at once, one ``[n_j, Q]``
    per job: the simulations of every mechanical job whose curves share one simulator and
    times (``Curve.simulate`` and ``t_s``, the same objects) in one batch, however many
    effects they are of. A wider batch costs less per row (``experiments/benchmark.py``'s
    throughput: with the mechanical extensions, 19.6 curves/s at batch 20, 70.4 at 200 and
    95.1 at 1000) and gives the same rows, bit for bit."""
    out: list[torch.Tensor | None] = [None] * len(jobs)
    force: list[torch.Tensor | None] = [None] * len(jobs)
    together: dict[tuple[int, int], list[int]] = {}  # (simulator, times) -> its jobs
    rows = {}  # job -> its simulator's genes and folds
    for j, (effect, curves, values) in enumerate(jobs):
        if effect.kind != "mechanical":
            continue
        if all(c.table is not None for c in curves):
            if effect.post is None:
                out[j] = _read_tables(curves, effect.mechanics(values, [c.speed for c in curves]))
            else:
                force[j] = _mechanical_forces(effect, curves, values)
            continue
        rows[j] = _simulator_rows(effect, curves, values)
        together.setdefault((id(curves[0].simulate), id(curves[0].t_s)), []).append(j)
    for js in together.values():
        params, fold = zip(*(rows[j] for j in js), strict=True)
        first = jobs[js[0]][1][0]
        made = first.simulate(torch.cat(params), torch.cat(fold), first.t_s)
        for j, part in zip(js, made.split([len(jobs[j][1]) for j in js]), strict=True):
            force[j] = part
    for j, (effect, curves, values) in enumerate(jobs):
        if out[j] is None:
            out[j] = _read_out(effect, curves, values, force[j])
    return out


def _read_out(effect: Effect, curves, values, force: torch.Tensor | None) -> torch.Tensor:
    """``[n, Q]``: the curves (their simulated mechanical ``force [n, T]``, or ``None`` for
    an output effect: the curves' own) read at their query points through ``effect``'s
    output transform, if any, the rows of each curve at once."""
    if effect.post is None:
        if all(c.t_s is curves[0].t_s for c in curves):  # one interpolation for all rows
            x = torch.stack([c.query_t for c in curves])
            return _interp(x, curves[0].t_s, force)
        return torch.cat(
            [_read(c.reading(force[i]), values[i : i + 1]) for i, c in enumerate(curves)]
        )
    out = torch.empty(len(curves), len(curves[0].query_d), dtype=torch.float64)
    for rows in _rows_by_curve(curves):
        c = curves[rows[0]]
        made = c if force is None else c.reading(force[rows])
        out[rows] = effect.post(made, values[rows]).to(out)
    return out


def _rows_by_curve(curves: list[Curve]) -> list[list[int]]:
    """The row indices of each distinct curve (by identity) in ``curves``."""
    groups: dict[int, list[int]] = {}
    for i, c in enumerate(curves):
        groups.setdefault(id(c), []).append(i)
    return list(groups.values())


def _mechanical_forces(effect: Effect, curves: list[Curve], values: torch.Tensor) -> torch.Tensor:
    """``[n, T]``: each row's curve simulated with its mechanical genes (module docstring),
    or read from its curve's table (:func:`tabulate`)."""
    if all(c.table is not None for c in curves):
        ext = effect.mechanics(values, [c.speed for c in curves])
        force = torch.empty(len(curves), len(curves[0].t_s), dtype=torch.float64)
        for rows in _rows_by_curve(curves):
            table = curves[rows[0]].table
            force[rows] = _mix_nodes(table[2], table, ext[rows])
        return force
    params, fold = _simulator_rows(effect, curves, values)
    return curves[0].simulate(params, fold, curves[0].t_s)


def _simulator_rows(effect: Effect, curves: list[Curve], values: torch.Tensor):
    """The simulator's genes ``[n, 13]`` (each curve's baseline genes, then ``effect``'s
    mechanical columns at ``values [n, g]``) and folds ``[n]`` of a mechanical effect's
    rows."""
    if any(c.simulate is None or c.genes is None for c in curves):
        raise ValueError(
            f"effect {effect.name!r} is mechanical: it needs curves that carry their baseline "
            "genes and a simulator (torchcell.diagnose.gap.Baseline.curve makes them)"
        )
    ext = effect.mechanics(values, [c.speed for c in curves])
    params = torch.cat([torch.stack([c.genes.double() for c in curves]), ext], 1)
    return params, torch.tensor([c.fold for c in curves])


def mechanical_genes(effect: Effect) -> list[int]:
    """The indices of ``effect``'s genes that set simulator columns: its mechanical part."""
    return [i for i, c in enumerate(effect.columns) if c is not None]


def at_mechanical(effect: Effect, u: torch.Tensor) -> torch.Tensor:
    """Genes ``[m, g]`` of ``effect``: its mechanical genes (:func:`mechanical_genes`) at
    unit coordinates ``u [m, d]``, the others at their null."""
    values = effect.null(len(u))
    for j, i in enumerate(mechanical_genes(effect)):
        values[:, i] = effect.genes[i].decode(u[:, j])
    return values


def nodes_per_gene(d: int) -> int:
    """:func:`tabulate`'s default nodes per gene for ``d`` mechanical genes: 17 for one or
    two, 9 for three (729 curves per fold), 5 beyond. The error between nodes falls as the
    spacing squared; on the real fits (experiments/table_error.py) 17 nodes keep one gene's
    under 0.006 mN, where 9 per gene left up to 0.01 mN of the relaxation's two and 5 per
    gene up to 0.47 mN of three genes (logs/table_error)."""
    return {1: 17, 2: 17, 3: 9}.get(d, 5)


def tabulate(effect: Effect, curves: list[Curve], nodes: int | None = None) -> list[Curve]:
    """``curves`` with ``effect``'s curves simulated on a grid of its mechanical genes,
    ``nodes`` values per gene evenly spaced in unit coordinates (:func:`nodes_per_gene`;
    one batch for all curves), so that :func:`evaluate` interpolates them
    (multi)linearly instead of simulating: for the many refits of a parametric bootstrap.
    Exact at the nodes. Of a composed effect (:func:`compose`) only the mechanical part is
    tabulated; its output transform then acts on the curve read from the table."""
    mech = mechanical_genes(effect)
    if not mech:
        raise ValueError(f"tabulate: {effect.name!r} has no mechanical genes to tabulate")
    per_gene = nodes if nodes is not None else nodes_per_gene(len(mech))
    u = torch.linspace(0.0, 1.0, per_gene, dtype=torch.float64)
    grid = torch.cartesian_prod(*[u] * len(mech)).reshape(-1, len(mech))  # [K, d], last fastest
    values = at_mechanical(effect, grid)
    bare = [replace(c, table=None) for c in curves]  # simulated, not read from a table
    rows = [c for c in bare for _ in range(len(grid))]
    made = _mechanical_forces(effect, rows, values.repeat(len(curves), 1))
    columns = tuple(MECHANICS.index(effect.columns[i]) for i in mech)
    genes = tuple(effect.genes[i] for i in mech)
    n = len(grid)
    return [
        replace(c, table=(columns, genes, made[k * n : (k + 1) * n])) for k, c in enumerate(curves)
    ]


def table_error(
    effect: Effect, curves: list[Curve], u: torch.Tensor, nodes: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """How far :func:`tabulate`'s multilinear reading of ``effect`` departs from simulating
    it: at unit coordinates ``u [m, d]`` of its ``d`` mechanical genes (the others at their
    null), on each of ``curves``. Returns ``(error, change)``, each ``[len(curves), m]``:
    the RMS (mN) over the query points of table − simulated, and of simulated − the
    baseline curve (how much the effect changes the curve there). NaN where a simulation
    failed."""
    mech = mechanical_genes(effect)
    u = torch.as_tensor(u, dtype=torch.float64)
    if u.ndim != 2 or u.shape[1] != len(mech) or not ((u >= 0) & (u <= 1)).all():
        raise ValueError(
            f"table_error: u must be [m, {len(mech)}] unit coordinates of {effect.name!r}'s "
            f"mechanical genes, in [0, 1]; got shape {tuple(u.shape)}"
            + (f", values in [{float(u.min()):g}, {float(u.max()):g}]" if u.numel() else "")
        )
    values = at_mechanical(effect, u)
    table = tabulate(effect, curves, nodes)
    every = values.repeat(len(curves), 1)
    simulated = evaluate(effect, [c for c in curves for _ in u], every)
    read = evaluate(effect, [c for c in table for _ in u], every)
    bare = evaluate(effect, curves, effect.null(len(curves))).repeat_interleave(len(u), 0)
    shape = (len(curves), len(u))
    error = ((read - simulated) ** 2).mean(1).sqrt().reshape(shape)
    return error, ((simulated - bare) ** 2).mean(1).sqrt().reshape(shape)


def _table_weights(table: tuple, ext: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The grid nodes ``[n, 2^d]`` (flat indices into the table) and weights ``[n, 2^d]``
    of the multilinear interpolation of :func:`tabulate`'s table at extension columns
    ``ext [n, len(MECHANICS)]``."""
    columns, genes, force = table
    d = len(columns)
    per_gene = round(len(force) ** (1.0 / d))
    index = torch.zeros(len(ext), 1, dtype=torch.long)
    weight = torch.ones(len(ext), 1, dtype=torch.float64)
    for column, gene in zip(columns, genes, strict=True):
        u = gene.encode(ext[:, column].double()) * (per_gene - 1)
        lo = u.floor().long().clamp(0, per_gene - 2)
        w = (u - lo).clamp(0.0, 1.0)
        index = torch.cat([index * per_gene + lo[:, None], index * per_gene + lo[:, None] + 1], 1)
        weight = torch.cat([weight * (1 - w[:, None]), weight * w[:, None]], 1)
    return index, weight


def _mix_nodes(nodes: torch.Tensor, table: tuple, ext: torch.Tensor) -> torch.Tensor:
    """``[n, X]``: the rows of ``nodes [K, X]`` (one per node of ``table``: its curves,
    whole or read at some points) mixed multilinearly at extension columns
    ``ext [n, len(MECHANICS)]`` (:func:`_table_weights`)."""
    index, weight = _table_weights(table, ext)
    return (nodes[index] * weight[..., None]).sum(1)


def _read_tables(curves: list[Curve], ext: torch.Tensor) -> torch.Tensor:
    """``[n, Q]``: each row's tabulated curve (multilinear between nodes) at its query
    points, for many rows at once (a bootstrap's replicates share their fold's curve and
    table): each table is read at the query points once, then mixed between nodes."""
    out = torch.empty(len(curves), len(curves[0].query_d), dtype=torch.float64)
    for rows in _rows_by_curve(curves):
        c = curves[rows[0]]
        force = c.table[2]
        nodes = _interp(c.query_t[None, :].expand(len(force), -1), c.t_s, force)  # [K, Q]
        out[rows] = _mix_nodes(nodes, c.table, ext[rows])
    return out


def get(name: str) -> Effect:
    """The implemented effect ``name``; a clear error for an unknown or unimplemented one."""
    if name not in REGISTRY:
        raise ValueError(f"unknown effect {name!r}; known: {', '.join(REGISTRY)}")
    effect = REGISTRY[name]
    if not effect.implemented:
        raise NotImplementedError(
            f"effect {name!r} ({effect.kind}: {effect.description}) is registered but not "
            "implemented in the simulator (see the README, sim-to-real gap diagnosis)"
        )
    return effect


def implemented() -> list[str]:
    return [n for n, e in REGISTRY.items() if e.implemented]
