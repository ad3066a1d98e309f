"""The one validator message: NAME must be ALLOWED; got VALUE."""

from __future__ import annotations

import numpy as np
import pytest

from swarmloc.errors import ConfigError, ProtocolError
from swarmloc.validate import check_bool, check_choice, check_int, check_real


def test_ints_say_their_bounds():
    assert check_int("n", np.int64(5), lo=1) == 5 and type(check_int("n", np.int64(5))) is int
    with pytest.raises(ConfigError, match=r"^n must be an int >= 1; got 0$"):
        check_int("n", 0, lo=1)
    with pytest.raises(ConfigError, match=r"^n must be an int in \[1, 9\]; got 12$"):
        check_int("n", np.int32(12), lo=1, hi=9)  # 12, not np.int32(12)
    with pytest.raises(ProtocolError, match=r"^m\.x must be an int <= 3; got True$"):
        check_int("m.x", True, hi=3, error=ProtocolError)  # a bool is no int
    with pytest.raises(ConfigError, match=r"got 2\.5"):
        check_int("n", 2.5)


def test_reals_are_finite_and_in_range():
    assert check_real("x", 3) == 3.0
    with pytest.raises(ConfigError, match=r"^x must be a finite number > 0; got 0$"):
        check_real("x", 0, lo=0, lo_open=True)
    with pytest.raises(ConfigError, match=r"^p must be a number in \[0, 1\); got 1\.0$"):
        check_real("p", 1.0, lo=0, hi=1, hi_open=True, what="a number")
    for bad in (float("nan"), float("inf"), "1", None):
        with pytest.raises(ConfigError, match="must be a finite number"):
            check_real("x", bad)


def test_choices_and_bools():
    assert check_choice("loss", "huber", ("linear", "huber")) == "huber"
    with pytest.raises(ConfigError, match=r"^loss must be one of \('linear', 'huber'\); got 'l2'$"):
        check_choice("loss", "l2", ("linear", "huber"))
    assert check_bool("refine", np.bool_(True)) is True
    with pytest.raises(ConfigError, match=r"^refine must be True or False; got 1$"):
        check_bool("refine", 1)
