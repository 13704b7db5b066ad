"""Idle worker threads sleep rather than spin: torch's OpenMP pool (set when spotter is imported) and onnxruntime's."""

from __future__ import annotations

import os
import subprocess
import sys


def _policy_seen(env_policy: str | None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if env_policy is not None:
        env["OMP_WAIT_POLICY"] = env_policy
    code = "import os, spotter, torch; print(os.environ['OMP_WAIT_POLICY'])"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True).stdout


def test_importing_spotter_makes_openmp_waiting_passive_unless_the_user_chose():
    assert _policy_seen(None).strip() == "PASSIVE"
    assert _policy_seen("ACTIVE").strip() == "ACTIVE"


def test_onnx_sessions_do_not_spin(tmp_path):
    import onnxruntime as ort
    import torch

    from spotter.vision.features.onnxnet import _session

    path = tmp_path / "id.onnx"
    torch.onnx.export(torch.nn.Identity(), torch.zeros(1, 3), str(path), opset_version=17, dynamo=False)
    session = _session(path)
    assert isinstance(session, ort.InferenceSession)
    assert session.get_session_options().get_session_config_entry("session.intra_op.allow_spinning") == "0"
