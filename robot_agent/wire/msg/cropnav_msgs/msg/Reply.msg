# The answer to a request: ok, or a message that says why not.
bool ok
string message
# What a program reads: srv/control's capability, srv/identify's proof; empty for most.
string data
