"""The tutorial's own LIBERO evaluation renders at 256 and downsamples to 224, as eval_libero_plus.py and the authors do."""
import importlib.util
import re
from pathlib import Path

TUTORIALS = Path(__file__).resolve().parents[2] / "tutorials"


def _train_libero():
    spec = importlib.util.spec_from_file_location("_train_libero_under_test", TUTORIALS / "train_libero.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_224_px_policies_are_evaluated_on_256_px_renders():
    tutorial = _train_libero()
    assert tutorial.eval_render_size(224) == 256
    assert tutorial.eval_render_size(64) == 64  # the CPU recipes render what they read
    source = (TUTORIALS / "train_libero.py").read_text()
    evaluation = source[source.index("def evaluate_policy("):]
    assert re.search(r'render_size = .*eval_render_size\(args\.image_size, ev\.render_size\)', evaluation)
    assert re.search(r'"render_size":\s*render_size', evaluation)
    assert '"render_size": args.image_size' not in evaluation


def test_eval_libero_plus_renders_at_256_by_default():
    """By default (no --render-size, no eval.render_size) the tutorial takes LIBERO-Plus's rule: 256 whatever the size."""
    from nowwam.eval.benchmarks import LIBERO_PLUS, EvalChoices

    source = (TUTORIALS / "eval_libero_plus.py").read_text()
    assert re.search(r'"--render-size".*default=None', source)
    assert re.search(r"render_size = args\.render_size if args\.render_size is not None else cfg\.eval\.render_size", source)
    for image_size in (64, 224):
        assert LIBERO_PLUS.env_options(EvalChoices(image_size=image_size))["render_size"] == 256
