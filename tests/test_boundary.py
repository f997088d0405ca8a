"""No Rust panic crosses into Python as anything but a krarup exception."""

import pytest

import krarup
import krarup._krarup as core


@pytest.mark.parametrize("release", [True, False], ids=["gil_released", "gil_held"])
def test_a_panic_in_the_core_becomes_an_internal_error_naming_the_cause(release):
    with pytest.raises(krarup.InternalError) as info:
        core._panic_in_core("block 7 missing from the pattern", release=release)
    message = str(info.value)
    assert "block 7 missing from the pattern" in message
    assert "bug" in message


def test_an_internal_error_is_a_krarup_error_not_a_base_exception():
    with pytest.raises(krarup.KrarupError):
        core._panic_in_core("x")
    assert issubclass(krarup.InternalError, Exception)


def test_the_module_still_works_after_a_panic(tmp_path):
    with pytest.raises(krarup.InternalError):
        core._panic_in_core("x")
    assert krarup.default_options()["method"] == "danish"
