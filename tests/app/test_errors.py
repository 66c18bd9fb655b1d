"""The library's exception for bad input and the command line's mapping of it to a flag."""

from __future__ import annotations

import pickle
import sys

import pytest

from RobotSlicer.Logic import RegistrationOptions
from RobotSlicer.Logic.app.cli import flag_of, input_error_line
from RobotSlicer.Logic.app.config import build_config, parse_assignment
from RobotSlicer.Logic.errors import InputError, leading_name


def test_input_error_is_a_value_error_carrying_the_parameter_its_message_names():
    exc = InputError("blur: must be a positive finite number, got -1")
    assert isinstance(exc, ValueError) and exc.parameter == "blur"
    assert InputError("x, y: expected (N, 3) point arrays").parameter == "x, y"
    assert InputError("--moving: no such file: a.vtk").parameter == "--moving"
    assert InputError("the file is empty").parameter is None
    assert InputError("anything", "registration.blur").parameter == "registration.blur"


def test_input_error_keeps_its_parameter_through_pickle():  # batch workers run in other processes
    exc = pickle.loads(pickle.dumps(InputError("odd message", "blur")))
    assert type(exc) is InputError and str(exc) == "odd message" and exc.parameter == "blur"


def test_library_checks_raise_input_error():
    with pytest.raises(InputError) as info:
        RegistrationOptions(blur=-1.0)
    assert info.value.parameter == "blur"


def test_configuration_errors_name_the_nested_parameter_and_its_flag():
    with pytest.raises(InputError) as info:
        build_config("lung", [parse_assignment("registration.blur=-1")])
    assert info.value.parameter == "config.registration.blur"
    assert input_error_line(info.value) == "--blur: must be a positive finite number, got -1"
    assert leading_name("config.registration: blur: must be") == "config.registration"


@pytest.mark.parametrize(
    ("parameter", "flag"),
    [("config.registration.blur", "--blur"), ("config.outputs.field_spacing", "--field-spacing"),
     ("config.registration.lddmm.control", "registration.lddmm.control"), ("--moving", "--moving"),
     ("points", None), (None, None)],
)
def test_flag_of_a_parameter(parameter, flag):
    assert flag_of(parameter) == flag


def test_a_line_without_a_flag_is_the_message_itself():
    assert input_error_line(InputError("x, y: the plan is too large\nmore")) == "x, y: the plan is too large"
    assert input_error_line(FileNotFoundError("--fixed: no such file: b.vtk")) == "--fixed: no such file: b.vtk"


def test_a_register_command_line_parses_without_the_training_code():
    """``build_parser(argv)`` for a command line that is not ``train`` leaves the training code (its synthetic pairs,
    scipy.optimize) unimported and parses exactly as the full parser does; ``train`` and ``--help`` get the
    training options."""
    import subprocess
    import sys

    argv = ["--threads", "1", "register", "--moving", "m.vtk", "--fixed", "f.vtk", "--out", "o", "--blur", "2"]
    code = ("import sys; from RobotSlicer.Logic.app.cli import build_parser; "
            f"args = build_parser({argv!r}).parse_args({argv!r}); "
            "print(sorted(m for m in ('RobotSlicer.Logic.drobot.training', 'RobotSlicer.Logic.synthetic') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    from RobotSlicer.Logic.app.cli import build_parser

    assert vars(build_parser(argv).parse_args(argv)) == vars(build_parser().parse_args(argv))
    train = ["train", "--epochs", "2", "--out", "t"]
    assert build_parser(train).parse_args(train).epochs == 2


def test_the_command_freezes_the_imported_objects_for_the_collector():
    """``main`` moves what is imported before it runs into the collector's permanent generation (a process-wide
    setting: checked in a child process); the collector stays enabled."""
    import subprocess
    import sys

    code = ("import gc; from RobotSlicer.Logic.app.cli import main; code = main(['--help']); "
            "print(gc.get_freeze_count() > 10000, gc.isenabled(), code)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "True True 0"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_memory_is_reused_without_new_page_faults():
    """After keep_freed_memory(), an 8 MB block freed and allocated again is served from the heap (a few page
    faults), where glibc's default maps it afresh (one fault per 4 KB page touched). Child processes: the setting
    is process-wide."""
    import subprocess

    code = ("import resource, sys, numpy as np\n"
            "from RobotSlicer.Logic.app.cli import keep_freed_memory\n"
            "taken = keep_freed_memory() if sys.argv[1] == 'on' else None\n"
            "a = np.ones(1 << 20); del a\n"
            "before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt\n"
            "b = np.ones(1 << 20)\n"
            "print(taken, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)\n")
    runs = {mode: subprocess.run([sys.executable, "-c", code, mode], capture_output=True, text=True,
                                 check=True).stdout.split() for mode in ("on", "off")}
    assert runs["on"][0] == "True"
    assert int(runs["on"][1]) < 200 < int(runs["off"][1])
