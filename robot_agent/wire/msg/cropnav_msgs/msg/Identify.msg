# A challenge to the agent (srv/identify): it answers, in the reply's data, an
# HMAC of this nonce, its robot name and its Zenoh id under the bus secret (or,
# on loopback without one, its per-run key), so that a dashboard can tell it
# from a process that merely took its port.
string nonce
