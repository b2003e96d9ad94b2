"""Check point files: reading, writing and the errors that name the file."""
from __future__ import annotations

import numpy as np
import pytest

from bathywarp.core.checkpoints import read_checkpoints, write_checkpoints
from bathywarp.core.errors import InputError


def test_checkpoints_read_write_and_errors(tmp_path):
    p = tmp_path / "cp.csv"
    write_checkpoints(p, [("a", 1.0, 2.0, -3.0), ("b", 4.0, 5.0, 6.0)], origin=np.array([100.0, 200.0, 0.0]))
    cp = read_checkpoints(p, origin=np.array([100.0, 200.0, 0.0]))
    assert cp.ids == ["a", "b"] and np.allclose(cp.xyz, [[1, 2, -3], [4, 5, 6]])
    (tmp_path / "semi.txt").write_text("p1;10.5;20;1\np2;11;21;2\n")
    assert np.allclose(read_checkpoints(tmp_path / "semi.txt").xyz[:, 0], [10.5, 11])
    (tmp_path / "dup.csv").write_text("id,x,y,z\na,1,2,3\na,1,2,3\n")
    with pytest.raises(InputError, match="line 3: duplicate"):
        read_checkpoints(tmp_path / "dup.csv")
    (tmp_path / "bad.csv").write_text("id,x,y,z\na,1,2,3\nb,1,x,3\n")
    with pytest.raises(InputError, match="line 3"):
        read_checkpoints(tmp_path / "bad.csv")
