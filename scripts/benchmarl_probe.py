"""Does a released BenchMARL run beside this package's pins? The measurement behind docs/world.md
("Ecosystems", BenchMARL).

Installs BenchMARL (default 1.5.1, the last that accepts torchrl 0.15) and its config libraries into a
temporary folder with ``pip --no-deps`` (nothing else in the environment changes), then in fresh
interpreters: imports it as released; imports it with ``SyncDataCollector`` aliased to TorchRL 0.15's
``Collector``; and runs a tiny experiment of each algorithm on ``FormationTaskClass`` mixed into
BenchMARL's ``TaskClass``. Prints one line per step: ``ok`` or the exception it ended on.

    python3 scripts/benchmarl_probe.py                 # 1.5.1: IQL, QMIX, MAPPO
    python3 scripts/benchmarl_probe.py --version 1.5.2
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile

ALIAS = "import torchrl.collectors as c; c.SyncDataCollector = c.Collector\n"

EXPERIMENT = """
from benchmarl.algorithms import {alg}Config
from benchmarl.environments.common import TaskClass
from benchmarl.experiment import Experiment, ExperimentConfig
from benchmarl.models.mlp import MlpConfig
from swarmq_torch.envs.benchmarl import FormationTaskClass

class FormationTask(FormationTaskClass, TaskClass):
    pass

task = FormationTask("formation", {{"world": {{"width": 6, "height": 6, "agents": 2, "roi_size": 3,
                                              "base_size": 3}}, "max_steps": 20}})
cfg = ExperimentConfig.get_from_yaml()
cfg.max_n_frames = 1000
cfg.on_policy_collected_frames_per_batch = cfg.off_policy_collected_frames_per_batch = 500
cfg.on_policy_n_envs_per_worker = cfg.off_policy_n_envs_per_worker = 5
cfg.off_policy_n_optimizer_steps = cfg.on_policy_n_minibatch_iters = 2
cfg.on_policy_minibatch_size = 100
cfg.evaluation = False
cfg.loggers = []
cfg.create_json = False
cfg.checkpoint_interval = 0
cfg.save_folder = {folder!r}
Experiment(task=task, algorithm_config={alg}Config.get_from_yaml(), model_config=MlpConfig.get_from_yaml(),
           critic_model_config=MlpConfig.get_from_yaml(), seed=0, config=cfg).run()
"""


def attempt(label: str, code: str, target: str) -> None:
    env = {**os.environ, "PYTHONPATH": target + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    lines = [ln for ln in p.stderr.strip().splitlines() if ln and not ln.startswith(" ")]
    lines = [
        ln for ln in lines if "Error" in ln.split(":")[0]
    ] or lines  # the exception, not its notes
    print(f"{label:<34} {'ok' if p.returncode == 0 else (lines[-1] if lines else p.returncode)}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--version", default="1.5.1", help="the BenchMARL release to probe")
    a = p.parse_args()
    with tempfile.TemporaryDirectory() as target:
        pkgs = [
            f"benchmarl=={a.version}",
            "hydra-core",
            "omegaconf",
            "antlr4-python3-runtime==4.9.3",
        ]
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", target, *pkgs],
                       check=True)  # fmt: skip
        attempt("import benchmarl (as released)", "import benchmarl.experiment", target)
        attempt("import benchmarl (with the alias)", ALIAS + "import benchmarl.experiment", target)
        for alg in ("Iql", "Qmix", "Mappo"):
            code = ALIAS + EXPERIMENT.format(alg=alg, folder=target)
            attempt(f"{alg} on FormationTask", code, target)


if __name__ == "__main__":
    main()
