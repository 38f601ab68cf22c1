"""Reading a run folder's result back, and writing a result into a folder (the Python API)."""

from __future__ import annotations

from swarmq_torch.runs.folder import RunFolder
from swarmq_torch.runs.outputs import write_outputs


def load_run(out):
    """The result of the run folder ``out``, rebuilt from its checkpoint (checked first): a
    :class:`~swarmq_torch.learn.tabular.result.TrainResult` for a tabular run, the trained policy
    for a deep one (:class:`~swarmq_torch.learn.deep.trainer.LoadedPolicy`)."""
    folder = RunFolder(out)
    if not folder.path.is_dir():
        raise FileNotFoundError(f"run: no such folder {folder.path}")
    ck = folder.checkpoint()
    return ck.family.load("loader")(ck.config, ck.payload, ck.run_id, ck.where)


def save_run(res, out, force: bool = False) -> dict:
    """Write a result's run folder (config, tables, summary, curve). The folder must be empty, hold
    this same run (``res.run_id``), or ``force`` must be given; returns the summary."""
    with RunFolder(out) as folder:
        info = folder.run_info()
        if info is None or res.run_id is None or info.get("run_id") != res.run_id:
            res.run_id = folder.start(res.config, force)
        else:
            res.config.save(folder.path / "config.json")
        summ = write_outputs(res, folder.path)
        folder.write_info(res.run_id, "finished", res.config)
    return summ
