"""The one-line progress display: on a terminal only, never under --quiet, messages kept."""

import io

from burstdepth.progress import Progress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_terminal_sees_the_count_and_the_message_on_one_line():
    terminal = _Terminal()
    with Progress("bursts", total=3, stream=terminal) as progress:
        progress.advance(message="alpha: done")
        progress.say("burstdepth: beta failed: no frames")
        progress.update(3, "gamma: done")
    text = terminal.getvalue()
    assert "bursts [1/3] alpha: done" in text and "bursts [3/3] gamma: done" in text
    assert "burstdepth: beta failed: no frames\n" in text
    assert "\n" not in text.replace("burstdepth: beta failed: no frames\n", "")  # the rest rewrites one line
    assert text.endswith("\r\x1b[K")  # closed: the next output starts on a clean line


def test_pipes_and_quiet_get_only_the_messages():
    for stream, quiet in ((io.StringIO(), False), (_Terminal(), True)):
        progress = Progress("steps", total=10, quiet=quiet, stream=stream)
        progress.advance(5, "training")
        progress.say("note: resumed")
        progress.close()
        assert stream.getvalue() == "note: resumed\n"
