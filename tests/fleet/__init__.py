"""Fleet layer tests: message schemas, the SQLite ledger, real Zenoh sessions on loopback."""
