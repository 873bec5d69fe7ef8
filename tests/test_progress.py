"""Progress bars written to a file or pipe redraw rarely, postfix updates included."""

import io

from tqdm import tqdm

from evta.progress import progress_bar, set_postfix


def _redraws(bar_factory, postfix) -> int:
    out = io.StringIO()
    bar = bar_factory(out)
    for i in range(500):
        bar.update(1)
        postfix(bar, i)
    bar.close()
    return out.getvalue().count("\r")


def test_a_bar_that_writes_to_a_file_does_not_redraw_every_update():
    # under pytest stderr is not a terminal: the file interval applies
    ours = _redraws(lambda f: progress_bar(total=500, file=f), lambda bar, i: set_postfix(bar, n=i))
    plain = _redraws(lambda f: tqdm(total=500, file=f, mininterval=30.0), lambda bar, i: bar.set_postfix(n=i))
    assert ours <= 4, ours
    assert plain >= 500  # tqdm's own set_postfix redraws on every call, whatever the interval
