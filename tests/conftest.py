"""The suite's options: --mode (tests/test_my_mode.py) and the `slow` marker (`-m "not slow"`: the quick part)."""


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: kill-and-resume, signal and regeneration tests (minutes of CPU)")


def pytest_addoption(parser):
    parser.addoption("--mode", action="append", default=[],
                     help="a memory mode for tests/test_my_mode.py to check (repeatable; default: the built-in ones)")
