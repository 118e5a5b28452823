//! The optional bearer token (`--token`) that every mutating call must carry.

use std::sync::Arc;

use super::error::ApiError;

/// `None`: no token configured, every call is allowed.
#[derive(Clone, Default)]
pub struct Token(Option<Arc<str>>);

impl Token {
    pub fn new(token: Option<String>) -> anyhow::Result<Token> {
        match token {
            None => Ok(Token(None)),
            Some(t) => {
                anyhow::ensure!(
                    !t.is_empty() && t.bytes().all(|b| b.is_ascii_graphic()),
                    "--token must be non-empty printable ASCII without spaces"
                );
                Ok(Token(Some(t.into())))
            }
        }
    }

    /// Checks an `Authorization` header value (`Bearer TOKEN`).
    pub fn check(&self, header: Option<&str>) -> Result<(), ApiError> {
        let Some(expected) = &self.0 else {
            return Ok(());
        };
        let given = match header {
            None => {
                return Err(ApiError::Unauthenticated(
                    "this server requires `Authorization: Bearer TOKEN` for changes".into(),
                ))
            }
            Some(h) => h
                .strip_prefix("Bearer ")
                .or_else(|| h.strip_prefix("bearer ")),
        };
        match given {
            Some(t) if constant_time_eq(t.trim().as_bytes(), expected.as_bytes()) => Ok(()),
            _ => Err(ApiError::Unauthenticated(
                "wrong or malformed bearer token".into(),
            )),
        }
    }
}

/// Compares without an early exit, so the time taken does not tell how much of a guess was right.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = a.len() ^ b.len();
    for i in 0..a.len().max(b.len()) {
        let x = a.get(i).copied().unwrap_or(0);
        let y = b.get(i).copied().unwrap_or(0);
        diff |= (x ^ y) as usize;
    }
    diff == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bearer_tokens_are_checked_exactly() {
        let open = Token::new(None).unwrap();
        assert!(open.check(None).is_ok());
        let t = Token::new(Some("s3cret".into())).unwrap();
        assert!(t.check(Some("Bearer s3cret")).is_ok());
        for bad in [
            None,
            Some("s3cret"),
            Some("Bearer s3cre"),
            Some("Bearer s3cret2"),
            Some("Basic s3cret"),
            Some("Bearer "),
        ] {
            assert!(
                matches!(t.check(bad), Err(ApiError::Unauthenticated(_))),
                "{bad:?}"
            );
        }
        assert!(Token::new(Some(String::new())).is_err());
        assert!(Token::new(Some("a b".into())).is_err());
    }
}
