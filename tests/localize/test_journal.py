"""The journal's settings line: what a resumed run must match."""
from slicecli.localize.conf import ImageLocalizeConf
from slicecli.localize.journal import settings_line


def test_the_export_cache_folder_is_not_a_setting_a_resume_must_match(tmp_path):
    """Where mode=onnx keeps its export (export_dir) changes no number: two runs that differ only
    there have one settings line (a moved cache folder would otherwise refuse --resume), while a
    setting that changes the computation (mode) still tells them apart."""
    def line(**est):
        conf = ImageLocalizeConf.from_dict({"estimator": "slice-loc", "estimator_conf": {"weights": "w.pt", **est}})
        return settings_line(conf, tmp_path, "C", "test")

    a, b = line(mode="onnx", export_dir="/tmp/a"), line(mode="onnx", export_dir="/tmp/b")
    assert a == b and "export_dir" not in a["estimator_conf"], a
    assert a["estimator_conf"] == {"weights": "w.pt", "mode": "onnx"}
    assert line(mode="fast") != a
