"""The cell controller: the pick loop, grasp policy, depth-guided approach, safety guard, the promoted model's
prediction and hot-load, retraining, daemon and control socket, and the config composed from the sections the
driver kinds register; beside them the operator CLI (`cell.cli`, `cell.commands`, `cell.web`), bring-up
(`cell.bringup`, `cell.handeye`, `cell.camera_view`) and evaluation (`cell.benchmark`, `cell.bench_*`,
`cell.closed_loop_*`, `cell.empty_eval`). The dataset store is `store/`, the network and training `model/`."""

__version__ = "0.1.0"
