"""Questions to the person at the rig: confirmations before anything moves, keys between steps.

Bringing a rig up (``dlotk rig calibrate``, ``dlotk rig record-targets``) asks a person to
act (free-drive an arm, press a key when the shape is right) and to confirm before an arm is
moved or released into free-drive. All of it goes through a :class:`Prompter`, one line of
text in and out, so the commands run the same on a terminal (:class:`TerminalPrompter`) and
in tests (:class:`ScriptedPrompter`).

The rule for motion (:func:`confirm_motion`): on a real rig a person types ``yes``; anything
else, or no answer, aborts with nothing moved. No flag skips it. The twin needs none.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from typing import Protocol

from dlotk.errors import DlotkError

CONFIRM_WORD = "yes"
"""What a person types to let an arm move or be free-driven."""


class PromptError(DlotkError):
    """A question got no usable answer: input ended, or the person declined."""


class Prompter(Protocol):
    """Asks a person one question and returns the line they typed (without the newline)."""

    def ask(self, message: str) -> str:
        """Show ``message`` and return the answer.

        Raises:
            PromptError: No answer can come (the input ended).
        """
        ...


class TerminalPrompter:
    """A :class:`Prompter` on the terminal: the message on stderr, the answer from stdin.

    Args:
        read: Reads one line after showing its argument (``input`` by default).
    """

    def __init__(self, read: Callable[[str], str] = input) -> None:
        self._read = read

    def ask(self, message: str) -> str:
        """Show ``message`` and read one line.

        Raises:
            PromptError: The input ended (not a terminal, or Ctrl-D).
        """
        try:
            return self._read(f"{message} ")
        except EOFError:
            raise PromptError(
                f"no answer to {message!r}: the input ended; run the command in a terminal"
            ) from None


class ScriptedPrompter:
    """A :class:`Prompter` that answers from a list, for tests and scripted sessions.

    Args:
        answers: The answers, in order.
        on_ask: Called with ``(message, answer number)`` before each answer is given: what a
            person would do before answering (in tests, move a fake robot's tool).

    Attributes:
        asked: Every message asked, in order.
    """

    def __init__(self, answers: Iterable[str], on_ask: Callable[[str, int], None] | None = None) -> None:
        self._answers = list(answers)
        self._on_ask = on_ask
        self.asked: list[str] = []

    def ask(self, message: str) -> str:
        """The next answer.

        Raises:
            PromptError: The answers ran out (as a terminal's input would end).
        """
        n = len(self.asked)
        self.asked.append(message)
        if n >= len(self._answers):
            raise PromptError(f"no answer to {message!r}: the scripted answers ran out after {n}")
        if self._on_ask is not None:
            self._on_ask(message, n)
        return self._answers[n]


def confirm_motion(prompter: Prompter, what: str, is_twin: bool) -> None:
    """Ask a person to type ``yes`` before ``what`` (an arm moves or goes into free-drive).

    Args:
        prompter: Who is asked.
        what: What is about to happen, as a clause: ``"the left arm (UR at 192.168.1.101)
            goes into free-drive"``.
        is_twin: The simulated twin, where nothing real moves: no question is asked.

    Raises:
        PromptError: Anything but ``yes`` was typed, or no answer came; nothing has moved.
    """
    if is_twin:
        return
    answer = prompter.ask(f"Next, {what}. Type {CONFIRM_WORD} to go on, anything else stops:")
    if answer.strip().lower() != CONFIRM_WORD:
        raise PromptError(
            f"not confirmed (answered {answer.strip()!r}): {what} did not happen, nothing moved"
        )


def choose(prompter: Prompter, message: str, keys: Mapping[str, str], default: str | None = None) -> str:
    """Ask until one of ``keys`` is typed; return it (an empty line gives ``default``).

    Args:
        prompter: Who is asked.
        message: The question; the keys and what they do are appended.
        keys: Key -> what it does (``{"": "record", "u": "undo", "q": "finish"}``); matched
            case-insensitively after stripping blanks.
        default: The key an empty line stands for (``None``: an empty line is asked again).

    Raises:
        PromptError: The input ended.
    """
    shown = ", ".join(f"{'Enter' if k == '' else k} = {v}" for k, v in keys.items())
    lowered = {k.lower(): k for k in keys}
    while True:
        answer = prompter.ask(f"{message} [{shown}]").strip().lower()
        if answer == "" and default is not None:
            return default
        if answer in lowered:
            return lowered[answer]
