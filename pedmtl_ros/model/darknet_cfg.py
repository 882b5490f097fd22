"""
Parse Darknet ``.cfg`` files into typed sections.

A cfg is a list of ``[section]`` headers, each followed by ``key=value`` lines. ``#`` and ``;``
start comments. The first section is ``[net]`` (or ``[network]``) and holds the input size.
"""

from dataclasses import dataclass, field
from pathlib import Path

from pedmtl_ros.errors import ConfigError

SUPPORTED = ('convolutional', 'maxpool', 'route', 'reorg', 'region', 'avgpool', 'softmax',
             'cost', 'dropout')


@dataclass(frozen=True)
class Section:
    """
    One ``[type]`` block of a cfg.

    :param kind: the section type, e.g. ``convolutional``
    :param options: the raw ``key -> value`` strings
    :param line: the 1-based line of the header, for messages
    :param source: the file (or ``<string>``) it came from
    """

    kind: str
    options: dict = field(default_factory=dict)
    line: int = 0
    source: str = '<string>'

    def where(self):
        """
        Name this section for an error message.

        :returns: ``source:line [kind]``
        """
        return f'{self.source}:{self.line} [{self.kind}]'

    def _number(self, key, default, kind, noun):
        raw = self.options.get(key)
        if raw is None:
            if default is None:
                raise ConfigError(self.where(), f'missing required option {key!r}')
            return kind(default)
        try:
            return kind(raw)
        except ValueError:
            raise ConfigError(self.where(), f'option {key}={raw!r} is not {noun}') from None

    def get_int(self, key, default=None):
        """
        Read an integer option.

        :param key: the option name
        :param default: the value when absent; ``None`` makes the option required
        :returns: the integer value
        :raises ConfigError: when the option is missing or not an integer
        """
        return self._number(key, default, int, 'an integer')

    def get_float(self, key, default=None):
        """
        Read a float option.

        :param key: the option name
        :param default: the value when absent; ``None`` makes the option required
        :returns: the float value
        :raises ConfigError: when the option is missing or not a number
        """
        return self._number(key, default, float, 'a number')

    def get_str(self, key, default):
        """
        Read a string option.

        :param key: the option name
        :param default: the value when absent
        :returns: the stripped string
        """
        return self.options.get(key, default).strip()

    def get_floats(self, key):
        """
        Read a comma-separated list of floats.

        :param key: the option name
        :returns: a tuple of floats (empty when absent)
        :raises ConfigError: when an element is not a number
        """
        raw = self.options.get(key, '')
        try:
            return tuple(float(v) for v in raw.split(',') if v.strip())
        except ValueError:
            raise ConfigError(self.where(), f'option {key}={raw!r} is not a number list') from None

    def get_ints(self, key):
        """
        Read a comma-separated list of integers.

        :param key: the option name
        :returns: a tuple of integers
        :raises ConfigError: when the option is missing or an element is not an integer
        """
        raw = self.options.get(key)
        if raw is None:
            raise ConfigError(self.where(), f'missing required option {key!r}')
        try:
            return tuple(int(v) for v in raw.split(',') if v.strip())
        except ValueError:
            raise ConfigError(self.where(),
                              f'option {key}={raw!r} is not an integer list') from None


def parse_cfg_text(text, source='<string>'):
    """
    Parse cfg text into sections.

    :param text: the cfg contents
    :param source: a name for messages
    :returns: a list of :class:`Section`, ``[net]`` first
    :raises ConfigError: on a malformed line, an unknown section or a missing ``[net]``
    """
    sections = []
    current = None
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split('#', 1)[0].split(';', 1)[0].strip()
        if not line:
            continue
        if line.startswith('['):
            if not line.endswith(']'):
                raise ConfigError(f'{source}:{number}',
                                  f'malformed section header {raw.strip()!r}')
            current = Section(line[1:-1].strip().lower(), {}, number, source)
            sections.append(current)
            continue
        if current is None:
            raise ConfigError(f'{source}:{number}', 'option before the first [section]')
        if '=' not in line:
            raise ConfigError(f'{source}:{number}', f'expected key=value, got {raw.strip()!r}')
        key, value = line.split('=', 1)
        current.options[key.strip()] = value.strip()
    if not sections or sections[0].kind not in ('net', 'network'):
        raise ConfigError(source, 'the first section must be [net]')
    for section in sections[1:]:
        if section.kind not in SUPPORTED:
            raise ConfigError(section.where(), f'unsupported layer type (supported: '
                                               f'{", ".join(SUPPORTED)})')
    return sections


def read_cfg(path):
    """
    Read and parse a cfg file.

    :param path: the ``.cfg`` file
    :returns: ``(text, sections)``
    :raises ConfigError: when the file is missing, unreadable or malformed
    """
    path = Path(path)
    try:
        text = path.read_text(encoding='utf-8')
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(str(path), f'cannot read cfg ({exc.__class__.__name__}: '
                                     f'{getattr(exc, "strerror", None) or exc})') from None
    return text, parse_cfg_text(text, str(path))
