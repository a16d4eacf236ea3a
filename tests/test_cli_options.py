"""One vocabulary: booleans read one way everywhere, the renamed options and their old spellings
(hidden from --help, one deprecation line on stderr each)."""
import pytest

from tempjax.cli import build_parser, main
from tempjax.cli.predict import model_from_args

TRUE = ["true", "True", "TRUE", "yes", "Yes", "on", "ON", "1"]
FALSE = ["false", "False", "no", "NO", "off", "Off", "0"]


@pytest.mark.parametrize("text, value", [(text, True) for text in TRUE]
                         + [(text, False) for text in FALSE])
def test_model_booleans(text, value):
    for model, option in (("periodic", "shared"), ("hypertime", "shared"),
                          ("perpetua", "chained")):
        args = build_parser("predict").parse_args(
            ["predict", "h.npz", "--model", model, f"--{option}", text, "--at", "0"])
        assert model_from_args(args).params[option] is value


@pytest.mark.parametrize("text, value", [("on", True), ("Yes", True), ("0", False),
                                         ("OFF", False)])
def test_node_booleans(text, value):
    args = build_parser("ros").parse_args(["ros", "navigator", "--view-descriptors", text])
    assert args.view_descriptors is value


def test_a_boolean_that_is_none_of_them(capsys):
    with pytest.raises(SystemExit):
        build_parser("ros").parse_args(["ros", "navigator", "--view-descriptors", "maybe"])
    assert "'maybe': expected true/false, yes/no, on/off or 1/0" in capsys.readouterr().err
    args = build_parser("predict").parse_args(["predict", "h.npz", "--model", "periodic",
                                               "--shared", "maybe", "--at", "0"])
    with pytest.raises(ValueError, match="--shared 'maybe': expected true/false, yes/no"):
        model_from_args(args)


@pytest.mark.parametrize("value", ["1e300", "16777217", "0", "-1", "nan", "inf", "x"])
@pytest.mark.parametrize("argv", [["evaluate", "set", "--out", "o"],
                                  ["features", "evolve", "set", "--generations", "1", "--out",
                                   "p.npz"]])
def test_pixel_distances_beyond_float32_pixels_are_refused(capsys, argv, value):
    for option in ("--tolerance-px", "--tolerance"):
        with pytest.raises(SystemExit) as caught:
            build_parser(argv[0]).parse_args([*argv, option, value])
        assert caught.value.code == 2
        assert (f"argument {option}: {value!r} is not a distance in pixels in (0, 16777216]"
                in capsys.readouterr().err)
    assert build_parser(argv[0]).parse_args([*argv, "--tolerance-px", "16777216"]
                                            ).tolerance_px == 2**24
    with pytest.raises(SystemExit):
        build_parser("features").parse_args(["features", "benchmark", "set", "--error-px", value])
    assert f"argument --error-px: {value!r} is not a distance in pixels" in capsys.readouterr().err


# (command line with the old spelling, the same with the new one, the old spelling, the attribute)
ALIASES = [
    (["demo", "--no-progress"], ["demo", "--quiet"], "--no-progress", "no_progress"),
    (["evaluate", "set", "--out", "o", "--tolerance", "12"],
     ["evaluate", "set", "--out", "o", "--tolerance-px", "12"], "--tolerance", "tolerance_px"),
    (["features", "evolve", "set", "--generations", "1", "--out", "p.npz", "--tolerance", "12"],
     ["features", "evolve", "set", "--generations", "1", "--out", "p.npz", "--tolerance-px",
      "12"], "--tolerance", "tolerance_px"),
    (["predict", "h.npz", "--model", "persistence", "--P-M", "0.3", "--at", "0"],
     ["predict", "h.npz", "--model", "persistence", "--p-m", "0.3", "--at", "0"], "--P-M",
     "param_P_M"),
    (["select", "h.npz", "--model", "emergence", "--P-F", "0.2", "--strategy", "all", "--at",
      "0", "--out", "s.npz"],
     ["select", "h.npz", "--model", "emergence", "--p-f", "0.2", "--strategy", "all", "--at",
      "0", "--out", "s.npz"], "--P-F", "param_P_F"),
]


@pytest.mark.parametrize("old, new, spelling, attribute", ALIASES,
                         ids=[f"{old[0]} {spelling}" for old, _, spelling, _ in ALIASES])
def test_an_old_spelling_sets_the_new_option_and_warns(capsys, old, new, spelling, attribute):
    renamed = build_parser(old[0]).parse_args(old)
    warning = capsys.readouterr().err
    assert warning.count("\n") == 1 and f"{spelling} is deprecated" in warning
    assert warning.startswith(f"tempjax {old[0]}") and ": warning: " in warning
    current = build_parser(new[0]).parse_args(new)
    assert capsys.readouterr().err == ""
    assert getattr(renamed, attribute) == getattr(current, attribute)
    assert vars(renamed) == vars(current)


@pytest.mark.parametrize("argv, old", [
    (["demo", "--help"], "--no-progress"), (["evaluate", "--help"], "--tolerance "),
    (["features", "evolve", "--help"], "--tolerance "), (["predict", "--help"], "--P-M"),
    (["simulate", "--help"], "[OUT]"), (["store", "export", "--help"], "[HISTORY]"),
])
def test_old_spellings_are_hidden_from_help(capsys, argv, old):
    with pytest.raises(SystemExit):
        main(argv)
    assert old not in capsys.readouterr().out


def test_simulate_takes_its_output_as_the_old_positional(tmp_path, capsys):
    out = tmp_path / "r.npz"
    assert main(["simulate", str(out), "--maps", "2", "--features-per-map", "3",
                 "--days", "2"]) == 0
    assert "the positional OUT is deprecated" in capsys.readouterr().err
    assert out.is_file()
    assert main(["simulate", str(out), "--out", str(out)]) == 2
    assert "given twice" in capsys.readouterr().err
    assert main(["simulate"]) == 2
    assert "--out is required" in capsys.readouterr().err


def test_store_export_takes_its_output_as_the_old_positional(tmp_path, capsys):
    pytest.importorskip("zarr")
    import tempjax as tj

    history = tj.datasets.simulate_route(num_maps=2, features_per_map=3, days=2).history
    history.save(tmp_path / "h.npz")
    store = str(tmp_path / "fleet.zarr")
    assert main(["store", "import", str(tmp_path / "h.npz"), store]) == 0
    assert main(["store", "export", store, str(tmp_path / "back.npz")]) == 0
    assert "the positional HISTORY is deprecated" in capsys.readouterr().err
    assert tj.History.load(tmp_path / "back.npz") == history
