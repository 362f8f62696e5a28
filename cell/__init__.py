"""The cell controller. Its own modules are the runtime: the config file (config), the drivers built from it
(hardware), the safety guard (safety), grasp policy (policy), depth-guided approach (approach), the promoted
model's prediction (depth_model), the pick loop (loop), the retrain scheduler (retrain), the daemon that runs
them and hot-loads each promoted model, and its control socket (daemon, control). Above it, each in its own
subpackage and imported by none of the runtime: the operator's command line (cli), bring-up and calibration
(bringup), the benchmark and its reports (evaluation), the web page and viewer (tools). docs/architecture.md
walks a poke and a retrain."""

__version__ = "0.1.0"
