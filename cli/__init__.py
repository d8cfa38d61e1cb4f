"""The click layer of mocap7 (installed as `mocap7.cli`): parse, call the
library, format. No domain logic lives here."""
