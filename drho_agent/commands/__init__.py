"""One module per drho-agent subcommand; ``HelpFormatter`` is their shared help layout."""

from __future__ import annotations

import argparse


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default after its help, except None and False: there the help itself
    says what leaving the option out means (argparse's own prints "(default: None)")."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False:
            return action.help
        return super()._get_help_string(action)
