"""The benchmark and its reports, in one place: collection on the simulated cell (`bench_collect`), the
fits (`bench_fit`, `autoencoder`, run in `worker_pool`), measurement at the test pokes (`bench_eval`), the
offline benchmark (`benchmark`) and its report (`report`, `report_figures`), the closed-loop bench
(`closed_loop_bench`, `closed_loop_runs`, `closed_loop_figures`) and the empty-bin check's error rates
(`empty_eval`). bench/ scripts are thin entry points into it. Above the runtime, which imports none of it;
the statistics and sensor baselines it uses stay in model/ (model.stats, model.baselines), which training
uses too."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]  # the repository: config/, the item sets, the default data/ of a run
