# The answer to a request: ok, or a message that says why not.
bool ok
string message
