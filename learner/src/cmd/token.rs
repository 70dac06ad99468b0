//! `learner token`: the shared secret of a cluster, made once. Writes 32 random bytes, hex-encoded, to `--out`
//! unless the file already holds a token, or the value of the environment variable `--from-env` names when that
//! is set, so that a compose cluster makes its token at first start and a user can bring their own.

use std::io::{Read, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use vsn_proto::transport::{TokenProblem, parse_token};

/// Options of `learner token`.
#[derive(Debug, Args)]
pub struct TokenArgs {
    /// The token file to make (mode 0600); kept when it already holds a token.
    #[arg(long)]
    pub out: PathBuf,
    /// Take the token from this environment variable when it is set and not empty (it then replaces what the
    /// file held).
    #[arg(long)]
    pub from_env: Option<String>,
}

/// Random bytes in a new token.
const TOKEN_BYTES: usize = 32;

/// A new random token: 32 bytes from the kernel's generator, as 64 hex digits.
fn random_token() -> Result<String> {
    let mut bytes = [0u8; TOKEN_BYTES];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut random| random.read_exact(&mut bytes))
        .context("cannot read /dev/urandom")?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Makes or keeps the token file; says which on `out`.
pub fn run(args: &TokenArgs, out: &mut dyn Write) -> Result<()> {
    let given = args.from_env.as_deref().and_then(|name| Some((name, std::env::var(name).ok()?)));
    let given = match given.as_ref().map(|(name, text)| (name, parse_token(text))) {
        Some((_, Ok(token))) => Some(token.to_owned()),
        Some((_, Err(TokenProblem::Empty))) | None => None,
        Some((name, Err(TokenProblem::NotAscii))) => {
            bail!("the token in ${name} holds characters other than printable ASCII")
        }
    };
    let token = match given {
        Some(token) => token,
        None if args.out.exists() => {
            // Read back as the learner and actors will, so that a broken file is said now.
            vsn_proto::transport::read_token(&args.out)?;
            writeln!(out, "token kept in {}", args.out.display())?;
            return Ok(());
        }
        None => random_token()?,
    };
    // Written beside the file and renamed over it: a reader never sees half a token.
    let partial = args.out.with_extension("partial");
    let mut file = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .truncate(true)
        .mode(0o600)
        .open(&partial)
        .with_context(|| format!("cannot create {}", partial.display()))?;
    file.write_all(token.as_bytes())
        .and_then(|()| file.sync_all())
        .with_context(|| format!("cannot write {}", partial.display()))?;
    std::fs::rename(&partial, &args.out).with_context(|| format!("cannot write {}", args.out.display()))?;
    writeln!(out, "token written to {}", args.out.display())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_token_is_made_once_then_kept_and_replaced_only_when_given() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("token");
        let args = TokenArgs { out: path.clone(), from_env: None };
        run(&args, &mut Vec::new()).unwrap();
        let first = vsn_proto::transport::read_token(&path).unwrap();
        assert_eq!(first.len(), 2 * TOKEN_BYTES);
        assert!(first.bytes().all(|b| b.is_ascii_hexdigit()), "{first}");
        let mut said = Vec::new();
        run(&args, &mut said).unwrap();
        assert_eq!(vsn_proto::transport::read_token(&path).unwrap(), first, "kept");
        assert!(String::from_utf8(said).unwrap().contains("kept"));
        assert_ne!(random_token().unwrap(), first, "random");
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(&path).unwrap().permissions().mode() & 0o777, 0o600);
    }
}
