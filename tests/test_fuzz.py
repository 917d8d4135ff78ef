"""Every reader of user files, fuzzed (issue: hardening, round two). See tests/fuzzing.py."""

import numpy as np
import pytest
from fuzzing import READERS, try_input
from hypothesis import HealthCheck, given, settings

EXAMPLES = 60  # per reader in the default suite; benchmarks/fuzz.py runs many more


@pytest.mark.parametrize("reader", READERS, ids=[r.name for r in READERS])
def test_reader_loads_valid_records_or_names_the_file(reader):
    @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True, suppress_health_check=list(HealthCheck))
    @given(reader.strategy())
    def check(data):
        try_input(reader, data)

    check()


# A damaged -meta.mat the fuzzer found that segfaults scipy 1.17.1's loadmat (zlib + base64 of
# its 888 bytes). Read in the helper process, it costs one frame, not the run.
SEGFAULTING_MAT = "eNrzdQzxcXRSMNUzUPB1DNFNy8xJVQjISSxJyy/KtVIoyC/OrNBRcC5KTSxJTVHIz7NS8M3PU3BJTVYwNFEwMLIyNrAysVQwMjAyYyADMHr68gGpACBmA2IOIObrkQJLsUL5TCBlUMwNxNk5xfGZeSmpFanFYHU8QCwAlQcBZijNxwARhJnLxtAAN5cHqo4Faj5UKVgO6GOwyZxAfADu0A/2+D1CrjxEvJSG5oPCwYMBORwYUMKXEQmDwiUtMbkkvyg+JbWgJIMBGg4cMOM6DjuAzOvAYx4zFDNC4yUzr6QoM684Mzk+NxHIquCEugcMHOod8HoLQ94ByrdwQPbfBgLuYYG6RxqIi/JLEksy8/PiS4oS84pzIGyI0xhg/k2gebwzMAAA1MVMxQ=="


def test_a_mat_file_that_segfaults_scipy_is_a_frame_error(tmp_path):
    import base64
    import subprocess
    import sys
    import zlib

    from workbench.datasets.base import FrameError
    from workbench.datasets.ycbv import read_meta

    p = tmp_path / "000007-meta.mat"
    p.write_bytes(zlib.decompress(base64.b64decode(SEGFAULTING_MAT)))
    direct = subprocess.run([sys.executable, "-c", f"import scipy.io; scipy.io.loadmat({str(p)!r})"], capture_output=True)
    assert direct.returncode == -11  # the library itself dies (if scipy fixes this, the helper stays harmless)
    from workbench.datasets.matfile import MatFileError, loadmat

    with pytest.raises(MatFileError, match="000007-meta.mat crashed the .mat reader"):
        loadmat(p)  # every variable, as scipy read it above
    with pytest.raises(FrameError, match="000007-meta.mat"):
        read_meta(p, 21)  # the variables it needs: refused, whatever the damage does
    # the next read gets a fresh helper
    import scipy.io

    q = tmp_path / "000008-meta.mat"
    scipy.io.savemat(q, {"cls_indexes": [[1]], "poses": np.concatenate([np.eye(3), np.ones((3, 1))], axis=1)[:, :, None]})
    assert read_meta(q, 21)["cls_indexes"].tolist() == [1]
