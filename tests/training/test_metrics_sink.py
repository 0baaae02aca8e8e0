"""One metrics sink: the CSV files both plotters read, the TorchRL logger as one more consumer, resume-safe."""
from nowwam.training.metrics_log import read_metrics
from tests.training.toy_run import make_trainer


class RecordingLogger:
    """A stand-in for a TorchRL logger: records ``log_scalar`` calls."""

    def __init__(self):
        self.calls = []

    def log_scalar(self, name, value, step=None):
        self.calls.append((name, step))


def test_the_sink_writes_train_and_eval_rows_and_feeds_the_logger_at_its_cadence(tmp_path):
    trainer = make_trainer(str(tmp_path), steps=3, ckpt_every=2, overrides=("train.log_every=2", "train.eval_every=2"))
    trainer.metrics.logger = logger = RecordingLogger()
    trainer.eval_fn = lambda model, step: {"score": float(step)}
    assert not hasattr(trainer, "history")
    trainer.train()
    assert sorted({s for n, s in logger.calls if n == "train/loss"}) == [2, 3]  # its cadence, and the last step
    assert [s for n, s in logger.calls if n == "eval/score"] == [2]
    series = read_metrics(tmp_path)  # what nowwam.viz.train_plots and the tutorial's loss curve read
    assert series["train/loss"][0] == [1, 2, 3] and series["eval/score"] == ([2], [2.0])
    assert [r["step"] for r in trainer.metrics.read()] == [1, 2, 3]


def test_a_resume_drops_the_rows_logged_after_its_checkpoint_from_both_files(tmp_path):
    first = make_trainer(str(tmp_path), steps=4, ckpt_every=2, overrides=("train.eval_every=1",))
    first.eval_fn = lambda model, step: {"score": 1.0}
    first.train()
    (tmp_path / "checkpoints" / "step_00000004.pt").unlink()  # as if killed after step 4 was logged
    resumed = make_trainer(str(tmp_path), steps=4, ckpt_every=2, overrides=("train.eval_every=1",))
    resumed.start()
    assert resumed.step == 2
    assert [r["step"] for r in resumed.metrics.read()] == [1, 2]
    assert [r["step"] for r in resumed.metrics.read_eval()] == [1, 2]
    resumed.close()


def test_the_metrics_files_are_never_written_through_a_planted_link(tmp_path):
    run, outside = tmp_path / "run", tmp_path / "precious.txt"
    outside.write_text("precious")
    make_trainer(str(run), steps=4, ckpt_every=2).train()
    (run / "checkpoints" / "step_00000004.pt").unlink()  # the resume rewrites the CSV without step 4's row
    (run / ".loss_curve.csv.tmp").symlink_to(outside)  # a fixed temp name, planted in a shared run folder
    (run / "eval_curve.csv").symlink_to(outside)  # and a link at a file the sink appends to
    resumed = make_trainer(str(run), steps=4, ckpt_every=2, overrides=("train.eval_every=1",))
    resumed.eval_fn = lambda model, step: {"score": 1.0}
    try:
        resumed.train()
    except OSError:
        pass  # refusing the link is fine too; writing through it is not
    assert outside.read_text() == "precious"
