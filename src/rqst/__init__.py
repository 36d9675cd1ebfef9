"""rqst: learning human objectives by evaluating hypothetical behaviour."""
