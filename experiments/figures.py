"""Figures 6 and 7, a confusion matrix and per-object glances vs N_opt, from the dynamic Table III runs.

Reads the run directories `table3.py` keeps (`<runs-dir>/<seq>-dynamic`):

  fig6.png            accuracy and average glances over the training epochs: the deterministic evaluation
                      after each epoch, mean and sd over seeds (metrics.jsonl `per_seed`), the training
                      batches' stochastic mean dotted (the quantity of the paper's Fig. 6), optimum dashed
  fig7.png            Gaussian KDE of the glance locations of `--fig7-episodes` stochastic episodes of one seed
                      at several epochs (checkpoint snapshots), normalised to a maximum of 1, sockets marked
  confusion.png       confusion matrix of the final deterministic policies (summed over seeds)
  glances_per_object.png  the final deterministic policies' glances per object against N_opt
  figures.json        the numbers behind all four

  python experiments/figures.py [--runs-dir runs/table3] [--seq lstm transformer] [--fig7-epochs 10 50 200]
"""

from __future__ import annotations

import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from experiments.args import RESULTS_DIR, Parser, nonnegative_int, positive_int, writable_dir  # noqa: E402
from experiments.provenance import provenance  # noqa: E402
from experiments.report import write_json  # noqa: E402
from experiments.rundirs import load_config, read_metrics  # noqa: E402
from experiments.script import ExperimentError, run_main, use_all_cpu_cores  # noqa: E402
from experiments.snapshots import available_epochs, restore_params  # noqa: E402

SCRIPT = "figures"
SEQS = ("lstm", "transformer")
COLORS = {"lstm": "tab:blue", "transformer": "tab:orange"}
NEAR_SOCKET_M = 0.02   # a glance within 2 cm (a quarter of the pad) of a socket centre counts as "on" it


def build_parser() -> Parser:
    p = Parser(prog="experiments/figures.py", description=__doc__.splitlines()[0])
    p.add_argument("--runs-dir", default="runs/table3", help="table3.py's --out-dir")
    p.add_argument("--seq", nargs="+", choices=SEQS, default=None,
                   help="sequence models (default: every one with a dynamic run in --runs-dir)")
    p.add_argument("--fig7-epochs", nargs="+", type=nonnegative_int, default=None,
                   help="epochs of Fig. 7 (default: every kept snapshot); 0 = after pre-training, recomputed")
    p.add_argument("--fig7-episodes", type=positive_int, default=1000, help="stochastic episodes per panel")
    p.add_argument("--fig7-seed", type=nonnegative_int, default=0, help="which of the run's seeds (index)")
    p.add_argument("--results-dir", default=str(RESULTS_DIR))
    return p


# ------------------------------------------------------------------------------------------- Fig. 6


def curves(lines: list[dict]) -> dict:
    """Per epoch: deterministic mean and sd over seeds, and the training batches' (stochastic) mean."""
    import numpy as np
    out = dict(epoch=[l["epoch"] for l in lines])
    for key, train_key in (("accuracy", "accuracy"), ("avg_glances", "glances")):
        if "per_seed" in lines[0]:
            per = np.asarray([l["per_seed"][key] for l in lines], float)          # [E, S]
            mean, sd = per.mean(1), per.std(1, ddof=1) if per.shape[1] > 1 else np.zeros(len(lines))
        else:
            mean, sd = np.asarray([l["deterministic"][key] for l in lines], float), np.zeros(len(lines))
        out[key] = dict(mean=mean.tolist(), sd=sd.tolist(), train=[l["train"][train_key] for l in lines])
    return out


def plot_fig6(data: dict, optimum_glances: float, path: Path) -> None:
    import matplotlib.pyplot as plt
    import numpy as np
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4))
    for ax, key, scale, label in ((axes[0], "accuracy", 100.0, "accuracy (%)"),
                                  (axes[1], "avg_glances", 1.0, "average glances N")):
        for seq, c in data.items():
            ep, m = np.asarray(c["epoch"]), c[key]
            mean, sd = scale * np.asarray(m["mean"]), scale * np.asarray(m["sd"])
            ax.plot(ep, mean, color=COLORS[seq], label=f"{seq} (deterministic, mean ± sd over seeds)")
            ax.fill_between(ep, mean - sd, mean + sd, color=COLORS[seq], alpha=0.25, lw=0)
            ax.plot(ep, scale * np.asarray(m["train"]), color=COLORS[seq], ls=":", lw=1,
                    label=f"{seq} (training batches, stochastic)")
        ref = 100.0 if key == "accuracy" else optimum_glances
        ax.axhline(ref, color="k", ls="--", lw=1,
                   label=f"optimum (100 %, E[N_opt] = {optimum_glances:.3f})" if key == "accuracy" else None)
        ax.set(xlabel="epoch", ylabel=label)
        ax.grid(alpha=0.3)
    axes[0].set_ylim(0, 102)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 3), fontsize=8, frameon=False)
    fig.suptitle("Fig. 6: accuracy and average number of glances over training")
    fig.tight_layout(rect=(0, 0.06 + 0.05 * (len(labels) > 3), 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------------- Fig. 7


def make_glance_sampler(config, table, model):
    """jitted (params, key, table) -> (glances [T+1, B, d] in [-1, 1], taken [T+1, B]) of
    `episodes` stochastic episodes (objects drawn uniformly, as in training)."""
    import jax
    import jax.numpy as jnp
    from hapticjax import env as env_lib
    from hapticjax.train import rollout

    env_params = env_lib.make_params(config.env)

    def sample(params, key, table, episodes):
        traj = rollout(model, params, key, env_params, table, episodes, config.env.horizon, deterministic=False)
        return jnp.clip(traj.glance, -1.0, 1.0), traj.live & ~traj.stopped
    return jax.jit(sample, static_argnums=3)


def kde_panel(points, lo, hi, size: int = 121):
    """Gaussian KDE (scipy) of glance points [n, 2] (metres) on a size x size mesh, max normalised to 1."""
    import numpy as np
    from scipy.stats import gaussian_kde
    xs, ys = np.linspace(lo[0], hi[0], size), np.linspace(lo[1], hi[1], size)
    mx, my = np.meshgrid(xs, ys)
    pts = np.asarray(points, float).T
    try:
        kde = gaussian_kde(pts)
    except np.linalg.LinAlgError:   # degenerate sample (e.g. all glances on one line): tiny jitter
        rng = np.random.default_rng(0)
        kde = gaussian_kde(pts + 1e-4 * rng.standard_normal(pts.shape))
    dens = kde(np.vstack([mx.ravel(), my.ravel()])).reshape(size, size)
    return dens / dens.max()


def plot_fig7(panels: dict, lo, hi, sockets, path: Path) -> None:
    import matplotlib.pyplot as plt
    seqs = list(panels)
    cols = max(len(panels[s]) for s in seqs)
    fig, axes = plt.subplots(len(seqs), cols, figsize=(2.6 * cols, 2.7 * len(seqs)), squeeze=False)
    for r, seq in enumerate(seqs):
        for c in range(cols):
            ax = axes[r][c]
            if c >= len(panels[seq]):
                ax.axis("off")
                continue
            epoch, dens = panels[seq][c]
            ax.imshow(dens, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="viridis", vmin=0, vmax=1)
            ax.scatter([s[0] for s in sockets], [s[1] for s in sockets], marker="+", s=80, c="lime", lw=1.5)
            ax.set_title(f"{seq}, epoch {epoch}", fontsize=9)
            ax.set_xticks([lo[0], 0, hi[0]])
            ax.set_yticks([lo[1], 0, hi[1]])
            ax.tick_params(labelsize=7)
    fig.suptitle("Fig. 7: glance-location density (KDE, max 1); + sockets", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------- final policies per object


def final_predictions(config, table, model, params_batched, key):
    """Deterministic final policy of every seed on every object: predicted label, glances, and whether
    the rollout itself classified correctly (the label is recomputed from the executed glances by the
    classifier; `agree` checks that against the rollout). Returns numpy arrays [S, K]."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from hapticjax import env as env_lib
    from hapticjax.pretrain import classify_logits
    from hapticjax.train import rollout, vmap_seeds

    env_params = env_lib.make_params(config.env)
    k = table.num_objects
    horizon = config.env.horizon

    def one(params, key, table):
        objects = jnp.arange(k, dtype=jnp.int32)
        traj = rollout(model, params, key, env_params, table, k, horizon, deterministic=True, object_index=objects)
        taken = traj.live & ~traj.stopped
        n = taken.sum(0).astype(jnp.int32)                                   # [K] glances per episode
        positions = jnp.swapaxes(traj.glance[:horizon], 0, 1)                # [K, T, d], first n executed
        labels = jnp.argmax(classify_logits(model, params, table, objects, positions, n), -1)
        correct = jnp.sum(traj.stopped & traj.live & traj.correct, 0) > 0
        return labels, n, correct

    fn = jax.jit(vmap_seeds(one, (0, None, None)))
    labels, n, correct = jax.device_get(fn(params_batched, key, table))
    return np.asarray(labels), np.asarray(n), np.asarray(correct)


def plot_confusion(mats: dict, names, path: Path) -> None:
    import matplotlib.pyplot as plt
    import numpy as np
    fig, axes = plt.subplots(1, len(mats), figsize=(4.6 * len(mats), 4.2), squeeze=False)
    for ax, (seq, m) in zip(axes[0], mats.items()):
        m = np.asarray(m, float)
        frac = m / np.maximum(m.sum(1, keepdims=True), 1)
        ax.imshow(frac, cmap="Blues", vmin=0, vmax=1)
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                if m[i, j]:
                    ax.text(j, i, int(m[i, j]), ha="center", va="center", fontsize=6,
                            color="white" if frac[i, j] > 0.5 else "black")
        acc = np.trace(m) / max(m.sum(), 1)
        ax.set(title=f"{seq}: final policies, {100 * acc:.1f} % correct", xlabel="predicted", ylabel="true",
               xticks=range(len(names)), yticks=range(len(names)))
        ax.tick_params(labelsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_per_object(per: dict, n_opt, path: Path) -> None:
    import matplotlib.pyplot as plt
    import numpy as np
    k = len(n_opt)
    x = np.arange(k)
    width = 0.8 / max(len(per), 1)
    fig, ax = plt.subplots(figsize=(9, 3.6))
    for i, (seq, g) in enumerate(per.items()):
        g = np.asarray(g, float)                        # [S, K]
        sd = g.std(0, ddof=1) if g.shape[0] > 1 else np.zeros(k)
        ax.bar(x + (i - (len(per) - 1) / 2) * width, g.mean(0), width, yerr=sd, color=COLORS[seq], capsize=2,
               label=f"{seq} (mean {g.mean():.2f})")
    ax.scatter(x, n_opt, marker="_", s=300, c="k", lw=2, zorder=3, label=f"N_opt (mean {np.mean(n_opt):.3f})")
    ax.set(xlabel="object", ylabel="glances", xticks=x, title="glances per object, final deterministic policies vs N_opt")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---------------------------------------------------------------------------------------------- main


def find_runs(runs_dir: Path, seqs) -> dict:
    found = {s: runs_dir / f"{s}-dynamic" for s in SEQS if (runs_dir / f"{s}-dynamic" / "eval.json").exists()}
    if seqs is None:
        if not found:
            raise ExperimentError(f"--runs-dir {runs_dir}: no finished dynamic run (<seq>-dynamic/eval.json); "
                                  f"run experiments/table3.py first")
        return found
    missing = [s for s in seqs if s not in found]
    if missing:
        raise ExperimentError(f"--runs-dir {runs_dir}: no finished dynamic run for {', '.join(missing)}")
    return {s: found[s] for s in seqs}


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    runs = find_runs(Path(args.runs_dir), args.seq)
    results = writable_dir(args.results_dir, "--results-dir")
    configs = {seq: load_config(d) for seq, d in runs.items()}
    for seq, cfg in configs.items():
        if cfg.env.fixed_n:
            raise ExperimentError(f"{runs[seq]}: not a dynamic run (fixed_n = {cfg.env.fixed_n})")
        if args.fig7_seed >= cfg.seeds:
            raise ExperimentError(f"--fig7-seed {args.fig7_seed}: {runs[seq]} has {cfg.seeds} seeds")
        if args.fig7_epochs:
            have = set(available_epochs(runs[seq])) | {0}
            bad = [e for e in args.fig7_epochs if e not in have]
            if bad:
                raise ExperimentError(f"--fig7-epochs {', '.join(map(str, bad))}: {runs[seq]} keeps epochs "
                                      f"{', '.join(map(str, sorted(have - {0})))} (and 0 is recomputed)")

    import matplotlib
    matplotlib.use("Agg")
    import jax
    import numpy as np
    from hapticjax import optimal
    from hapticjax.networks import HapticModel
    from hapticjax.pretrain import run_host_loop
    from hapticjax.run import seed_keys
    from hapticjax.table import load_or_build_table
    from hapticjax.train import make_train
    from hapticjax.world.objects import SOCKETS, load_object_set

    first = next(iter(configs.values()))
    objects = load_object_set(first.env.objects)
    opt = optimal.expected_glances(objects) if objects.kind == "composite" else None
    optimum_glances = opt.expected_glances if opt else float("nan")
    out = dict(provenance(SCRIPT, argv), runs={s: str(d) for s, d in runs.items()})

    # Fig. 6
    data = {seq: curves(read_metrics(d)) for seq, d in runs.items()}
    plot_fig6(data, optimum_glances, results / "fig6.png")
    out["fig6"] = dict(optimum_glances=optimum_glances, curves=data)

    out["fig7"], out["final"] = {}, {}
    panels, mats, per_object = {}, {}, {}
    tables = {}
    for seq, d in runs.items():
        cfg = configs[seq]
        key = (cfg.env.objects, cfg.env.grid)
        if key not in tables:
            tables[key] = load_or_build_table(cfg.env.objects, cfg.env.grid, progress=False)
        table = tables[key]
        trainer = make_train(cfg, table)
        k_init, _, k_eval = seed_keys(cfg)
        lo, hi = np.asarray(table.lo, float), np.asarray(table.hi, float)

        # Fig. 7: glance densities at the chosen epochs
        epochs = args.fig7_epochs or available_epochs(d)
        sampler = make_glance_sampler(cfg, table, trainer.model)
        panels[seq], out["fig7"][seq] = [], []
        for epoch in sorted(set(epochs)):
            if epoch == 0:   # after pre-training, recomputed as run_training computes it (host loop)
                fresh, k_pre = jax.jit(trainer.fresh_params_fn)(k_init[args.fig7_seed], table)
                params = run_host_loop(trainer.pretrainer, k_pre, fresh, table)[0]
            else:
                params = jax.tree.map(lambda x: x[args.fig7_seed], restore_params(d, epoch, cfg, table))
            key_e = jax.random.fold_in(k_eval[args.fig7_seed], 2_000_000 + epoch)
            glances, taken = jax.device_get(sampler(params, key_e, table, args.fig7_episodes))
            pts = lo + (np.asarray(glances)[np.asarray(taken)] + 1.0) / 2.0 * (hi - lo)     # [n, 2] metres
            panels[seq].append((epoch, kde_panel(pts, lo, hi)))
            dist = np.min(np.linalg.norm(pts[:, None, :] - np.asarray(SOCKETS)[None], axis=-1), axis=1)
            out["fig7"][seq].append(dict(epoch=epoch, glances=int(len(pts)),
                                         glances_per_episode=float(len(pts) / args.fig7_episodes),
                                         near_socket=float(np.mean(dist < NEAR_SOCKET_M)),
                                         sigma=float(np.exp(np.asarray(trainer.model.apply(
                                             {"params": params}, method=HapticModel.log_sigma))).mean())))

        # final deterministic policies: confusion matrix and glances per object
        params = restore_params(d, cfg.train.epochs, cfg, table)
        labels, n, correct = final_predictions(cfg, table, trainer.model, params, k_eval[0])
        k = table.num_objects
        mat = np.zeros((k, k), int)
        for s in range(labels.shape[0]):
            for true, pred in enumerate(labels[s]):
                mat[true, pred] += 1
        mats[seq], per_object[seq] = mat.tolist(), n.tolist()
        out["final"][seq] = dict(epoch=cfg.train.epochs, seeds=cfg.seeds, confusion=mat.tolist(),
                                 glances=n.tolist(), accuracy=float(np.trace(mat) / mat.sum()),
                                 avg_glances=float(n.mean()),
                                 label_agreement=float(np.mean((labels == np.arange(k)) == correct)))

    names = list(objects.object_names)
    plot_fig7(panels, lo, hi, SOCKETS, results / "fig7.png")
    plot_confusion(mats, names, results / "confusion.png")
    n_opt = opt.per_object if opt else [float("nan")] * len(names)
    plot_per_object(per_object, n_opt, results / "glances_per_object.png")
    out["n_opt"] = list(n_opt)
    out["object_names"] = names
    write_json(results / "figures.json", out)
    for name in ("fig6.png", "fig7.png", "confusion.png", "glances_per_object.png", "figures.json"):
        print(results / name)
    return 0


if __name__ == "__main__":
    use_all_cpu_cores()
    sys.exit(run_main("figures", main, None))
