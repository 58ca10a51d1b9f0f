"""The sensing report: the paper's classifiers and ours, cross-validated on the same
simulated datasets, beside the paper's numbers (Table 1, Fig. 9)."""

from __future__ import annotations

import jax
import numpy as np

from tactile_bb.sensing.orientation import leave_one_run_out, off_grid_errors, prepare_windows, summarise_errors
from tactile_bb.sensing.radial import (contact_features, cross_validated_errors, fit_linear, ours_design,
                                       paper_design, preprocess_counts, standard_error)

PAPER = dict(radial_se_mm={"1": 2.78, "2": 1.82, "3": 4.37, "4": 5.68, "combined": 4.98},
             orientation_mean_deg=-2.2, orientation_se_deg=21.2)


def radial_features(data: dict):
    """Smoothed deflection of each run, then (f1, our design rows)."""
    meta = data["metadata"]
    deflection = preprocess_counts(data["counts"], meta["full_scale_rad"], meta["sample_rate_hz"])
    features = jax.vmap(lambda d: contact_features(d, meta["sample_rate_hz"]))(deflection)
    features = np.asarray(features)
    return features[:, 0], np.asarray(ours_design(features))


def radial_report(data: dict, seed: int = 0, features=None) -> dict:
    """Cross-validated standard error (mm) per whisker and for all together, both
    methods, and the speed-confound ablation (fit on the slower half, test on the faster).
    ``features``: ``radial_features(data)`` if already computed."""
    f1, ours = radial_features(data) if features is None else features
    target = np.asarray(data["distance_from_tip_mm"], float)
    whisker = np.asarray(data["whisker"])
    out = {}
    for name, design in (("paper", np.asarray(paper_design(f1))), ("ours", ours)):
        per = cross_validated_errors(design, target, whisker, seed=seed)
        combo = cross_validated_errors(design, target, np.zeros_like(whisker), seed=seed)
        se = {str(w + 1): standard_error(per[whisker == w]) for w in np.unique(whisker)}
        se["combined"] = standard_error(combo)
        out[name] = se
    rate = np.asarray(data["turn_rate"])
    slow = rate <= np.median(rate)
    ablation = {}
    for name, design in (("paper", np.asarray(paper_design(f1))), ("ours", ours)):
        fit = fit_linear(design[slow], target[slow])
        ablation[name] = standard_error(design[~slow] @ np.asarray(fit.coef) - target[~slow])
    return dict(radial_se_mm=out, speed_ablation_se_mm=ablation)


def orientation_report(data: dict) -> dict:
    """Every estimator's errors (`summarise_errors`) over all runs, as the paper
    counts them, and over the runs that detected a contact (``contact_*``: a run
    that touched nothing gives no report on the robot), and between the templates."""
    meta = data["metadata"]
    windows = prepare_windows(data["counts"], data["onset"], meta["full_scale_rad"], meta["sample_rate_hz"])
    angle, contact = np.asarray(data["angle_deg"], float), np.asarray(data["onset"]) >= 0
    errors = leave_one_run_out(windows, angle, data["run"], contact)
    off_grid = off_grid_errors(windows, angle, contact)
    held = np.isin(angle, np.unique(angle)[1::2])
    out = {}
    for name, e in errors.items():
        touched = summarise_errors(e[contact], angle[contact])
        out[name] = dict(summarise_errors(e, angle),
                         contact_se_deg=touched["se_deg"], contact_mean_abs_deg=touched["mean_abs_deg"],
                         off_grid_mean_abs_deg=float(np.mean(np.abs(off_grid[name]))),
                         off_grid_rms_deg=float(np.sqrt(np.mean(np.square(off_grid[name])))),
                         off_grid_contact_mean_abs_deg=float(np.mean(np.abs(off_grid[name][contact[held]]))))
    return out


def calibration_posterior(f1, distance_mm, seed: int = 0, num_walkers: int = 16, num_steps: int = 1500):
    """emcee posterior of one whisker's line r = a1 f1 + a0 with Gaussian noise sigma:
    samples ``[n, 3]`` of (a0, a1, sigma) and the posterior-predictive spread (mm) at
    the data, the sigma_r a mapping model should be handed."""
    import emcee

    f1, distance_mm = np.asarray(f1, float), np.asarray(distance_mm, float)
    scale = f1.std() or 1.0
    x = (f1 - f1.mean()) / scale  # a well-conditioned parameterisation for the walkers

    def log_prob(theta):
        b0, b1, log_sigma = theta.T
        resid = distance_mm[None] - (b0[:, None] + b1[:, None] * x[None])
        sigma = np.exp(log_sigma)
        return -0.5 * np.sum(resid**2, 1) / sigma**2 - len(x) * log_sigma

    rng = np.random.default_rng(seed)
    slope, intercept = np.polyfit(x, distance_mm, 1)
    start = np.array([intercept, slope, np.log(np.std(distance_mm - (intercept + slope * x)) + 1e-3)])
    p0 = start + 1e-3 * rng.standard_normal((num_walkers, 3))
    sampler = emcee.EnsembleSampler(num_walkers, 3, log_prob, vectorize=True)
    sampler.random_state = np.random.RandomState(seed).get_state()  # emcee's own generator, seeded
    sampler.run_mcmc(p0, num_steps, progress=False)
    chain = sampler.get_chain(discard=num_steps // 3, flat=True)
    b0, b1, sigma = chain[:, 0], chain[:, 1], np.exp(chain[:, 2])
    a1 = b1 / scale
    a0 = b0 - a1 * f1.mean()
    mean_pred = b0[:, None] + b1[:, None] * x[None]  # [samples, N]
    predictive = np.sqrt(np.mean(sigma**2) + np.mean(np.var(mean_pred, 0)))
    return np.stack([a0, a1, sigma], -1), float(predictive)


def sensing_report(radial: dict, orientation: dict, seed: int = 0) -> dict:
    """Everything ``tactile-bb sensing-report`` prints and writes (plain data)."""
    features = radial_features(radial)
    rad = radial_report(radial, seed, features)
    ori = orientation_report(orientation)
    f1 = features[0]
    whisker = np.asarray(radial["whisker"])
    sigma_r = {}
    for w in np.unique(whisker):
        _, spread = calibration_posterior(f1[whisker == w], radial["distance_from_tip_mm"][whisker == w], seed)
        sigma_r[str(w + 1)] = spread
    methods = {}
    # Our orientation estimator is the angle posterior; the regression and the template
    # interpolation are kept beside it.
    for name, angle_method in (("paper", "paper"), ("ours", "posterior")):
        methods[name] = dict({f"orientation_{k}": v for k, v in ori[angle_method].items()},
                             radial_se_mm=rad["radial_se_mm"][name], speed_ablation_se_mm=rad["speed_ablation_se_mm"][name])
    extra = {key: {f"orientation_{k}": v for k, v in ori[method].items()}
             for key, method in (("angle_regression", "regression"), ("template_interpolation", "interpolated"))}
    return dict(methods, **extra, paper_published=PAPER, calibrated_sigma_r_mm=sigma_r,
                sensor_noise_counts=radial["metadata"]["noise_counts"],
                radial_runs=int(len(whisker)), orientation_runs=int(len(orientation["run"])),
                orientation_runs_without_contact=int(np.sum(np.asarray(orientation["onset"]) < 0)))


def format_report(report: dict) -> str:
    """A Table 1 / Fig. 9 style text table."""
    keys = list(report["paper"]["radial_se_mm"])
    lines = ["radial standard error (mm, cross-validated)", "method      " + "".join(f"{k:>10s}" for k in keys)]
    for name in ("paper", "ours"):
        lines.append(f"{name:12s}" + "".join(f"{report[name]['radial_se_mm'][k]:10.2f}" for k in keys))
    pub = report["paper_published"]["radial_se_mm"]
    lines.append("published   " + "".join(f"{pub.get(k, float('nan')):10.2f}" for k in keys))
    lines += ["", "speed confound (fit on slow whisks, test on fast): "
              + ", ".join(f"{n} {report[n]['speed_ablation_se_mm']:.2f} mm" for n in ("paper", "ours")),
              "", f"orientation error (deg, leave-one-run-out; {report['orientation_runs_without_contact']} of "
              f"{report['orientation_runs']} runs detected no contact)",
              f"{'':28s}{'all runs':>16s}{'runs with a contact':>22s}", f"{'':28s}{'mean':>8s}{'se':>8s}{'se':>11s}{'mean abs':>11s}"]
    rows = [("paper", report["paper"]), ("ours (angle posterior)", report["ours"]),
            ("angle regression", report["angle_regression"]), ("template interpolation", report["template_interpolation"])]
    for name, r in rows:
        lines.append(f"{name:28s}{r['orientation_mean_deg']:8.1f}{r['orientation_se_deg']:8.1f}"
                     f"{r['orientation_contact_se_deg']:11.1f}{r['orientation_contact_mean_abs_deg']:11.1f}")
    lines.append(f"{'published':28s}{report['paper_published']['orientation_mean_deg']:8.1f}"
                 f"{report['paper_published']['orientation_se_deg']:8.1f}")
    lines += ["", "walls between the template angles (templates every 20 deg, tested half-way):"]
    for name, r in rows:
        lines.append(f"{name:28s}mean abs {r['orientation_off_grid_mean_abs_deg']:5.1f} deg, "
                     f"rms {r['orientation_off_grid_rms_deg']:5.1f} deg")
    lines += ["", "calibrated sigma_r per whisker (mm, emcee posterior predictive): "
              + ", ".join(f"{k}: {v:.2f}" for k, v in report["calibrated_sigma_r_mm"].items()),
              f"simulated sensor noise: {report['sensor_noise_counts']} ADC counts (16-bit)"]
    return "\n".join(lines)
