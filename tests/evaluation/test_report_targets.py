"""The benchmark report judges issue 24's targets: consumer <= 0.80 with the interval below 0.90, adversarial <= 0.45
below 0.55, and discarding the 20 % most uncertain pokes >= 20 % with the interval above 0."""

from cell.evaluation.report import headline_markdown


def results(ratio: float, hi: float, reduction: tuple) -> dict:
    rows = {"lldbp_rgbd": {"rmse_mm": 17.0}, "sls_raw": {"rmse_mm": 20.0}}
    return {"datasets": {"consumer": rows},
            "paired": {"consumer": {"dbp": "lldbp_rgbd", "baseline": "sls_raw", "ratio": ratio, "lo": ratio - 0.05, "hi": hi,
                                    "n": 100, "episodes": 10}},
            "discard": {"consumer": {"lldbp_rgbd": {"fractions": [0.0, 0.2], "per_seed": [{"reduction": [[0, 0, 0], list(reduction)]}]}}}}


def test_a_consumer_ratio_of_085_misses_issue_24s_target_and_079_below_088_meets_it():
    missed = "\n".join(headline_markdown(results(0.85, 0.89, (0.18, 0.05, 0.3))))
    assert "Target: <= 0.80 with the interval wholly below 0.90: **missed**: the ratio is 0.05 above 0.80" in missed
    assert "Target: >= 20 % with the interval excluding 0: met by 0 of 1" in missed
    met = "\n".join(headline_markdown(results(0.79, 0.88, (0.25, 0.1, 0.4))))
    assert "**met**." in met and "met by 1 of 1" in met
