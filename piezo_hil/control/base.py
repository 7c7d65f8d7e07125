"""What every controller exposes for logging: its last step's terms and its estimates."""

from __future__ import annotations


class LoggedTerms:
    """Mixin for controllers that keep their last step's terms in ``self._last``.

    ``term_names`` names the entries of ``_last`` in order; ``theta_names`` the adapted
    parameters (none for a fixed-gain controller, which is what ``theta`` returns here).
    """

    term_names: tuple[str, ...] = ()
    theta_names: tuple[str, ...] = ()
    _last: tuple[float, ...]

    @property
    def terms(self) -> dict[str, float]:
        """The last step's internal terms, by name."""
        return dict(zip(self.term_names, self._last))

    def term_values(self) -> tuple[float, ...]:
        """The last step's terms in ``term_names`` order (no dict built: cheap per tick)."""
        return self._last

    @property
    def theta(self) -> tuple[float, ...]:
        """Current parameter estimates, in ``theta_names`` order."""
        return ()
