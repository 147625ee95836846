"""An immutable record with typed fields, for the client commands' start-up path.

The config's sections are frozen dataclasses; the few types that ``nsbc-rt status``,
``stop``, ``abort`` ... build before they contact the daemon
(:class:`nsbc_rt.config.daemon.DaemonConfig`, :class:`nsbc_rt.config.locate.Place`)
derive from :class:`Record` instead.  It needs neither :mod:`dataclasses` (which
imports :mod:`inspect`: about 9 ms) nor :mod:`typing` (``typing.NamedTuple``: about
3 ms), and those start-ups are measured against ``python -c "import zenoh"``
(docs/BENCHMARKS.md (f)).  Nothing here runs per sample.
"""

from __future__ import annotations


class Record:
    """Base of an immutable record whose fields are its ``__slots__``.

    A subclass names its fields in ``__slots__`` (in order), annotates each with its
    type and sets them all in ``__init__`` through :meth:`_set`.  Then, as a frozen
    dataclass: a field cannot be set or deleted (:class:`AttributeError`); two records
    are equal when they are of the same class and their fields are; a record hashes
    by its fields, shows them in its ``repr``, copies and pickles;
    :meth:`replace` makes a changed copy (``dataclasses.replace``'s role).
    """

    __slots__ = ()

    def _set(self, values: dict) -> None:
        """Set every field from ``values`` (the ``locals()`` of ``__init__``)."""
        for name in self.__slots__:
            object.__setattr__(self, name, values[name])

    def _fields(self) -> tuple:
        return tuple(getattr(self, name) for name in self.__slots__)

    def replace(self, **changes):
        """A copy with the fields of ``changes`` replaced."""
        return type(self)(**{**dict(zip(self.__slots__, self._fields(), strict=True)),
                             **changes})

    def __setattr__(self, name: str, value) -> None:
        raise AttributeError(f"{type(self).__name__} is immutable: use replace({name}=...)")

    def __delattr__(self, name: str) -> None:
        raise AttributeError(f"{type(self).__name__} is immutable")

    def __eq__(self, other) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return self._fields() == other._fields()

    def __hash__(self) -> int:
        return hash((type(self).__name__, self._fields()))

    def __repr__(self) -> str:
        fields = ", ".join(f"{name}={value!r}"
                           for name, value in zip(self.__slots__, self._fields(), strict=True))
        return f"{type(self).__name__}({fields})"

    def __reduce__(self):
        return type(self), self._fields()
