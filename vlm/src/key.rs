//! The content key of a chat-completions request, and the two directions
//! between the engine's recorded request (images by hash) and the OpenAI
//! JSON body (images as data URLs).
//!
//! The key is the SHA-256 of the compact JSON of `(request, messages)`, with
//! the request's `endpoint` left out: the same model with the same decoding
//! parameters and the same messages (the same image bytes) is the same
//! request wherever it is served. `docs/FORMAT.md` gives it byte for byte.

use std::collections::BTreeMap;

use base64::Engine as _;
use cleartrace_schemas::{sha256_hex, ChatMessage, ChatRole, ContentPart, VlmRequest};
use serde_json::{json, Map, Value};

/// The content key of a request: model, decoding parameters and the
/// messages, whose image parts name the image bytes by their SHA-256.
pub fn cache_key(request: &VlmRequest, messages: &[ChatMessage]) -> String {
    let keyed = VlmRequest {
        endpoint: None,
        ..request.clone()
    };
    // Serialising strings, numbers and maps of JSON values cannot fail.
    let bytes = serde_json::to_vec(&(keyed, messages)).unwrap_or_default();
    sha256_hex(&bytes)
}

/// An image sent in a request: its hash (as in the recorded message), media
/// type and bytes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SentImage {
    pub sha256: String,
    pub media_type: String,
    pub data: Vec<u8>,
}

/// An OpenAI request body read back into the engine's terms.
#[derive(Debug, Clone, PartialEq)]
pub struct KeyedRequest {
    pub request: VlmRequest,
    pub messages: Vec<ChatMessage>,
    /// The images of data URLs, in order of appearance, each once.
    pub images: Vec<SentImage>,
    /// `stream: true` was asked for (not part of the key).
    pub stream: bool,
    /// `stream_options.include_usage` was asked for (not part of the key).
    pub include_usage: bool,
    pub key: String,
}

/// Body fields that do not change the reply, so are not part of the key.
const TRANSPORT_FIELDS: &[&str] = &["stream", "stream_options", "user", "store", "metadata"];

/// Reads an OpenAI chat-completions request body.
///
/// The fields the engine sends map to the same [`VlmRequest`] and messages
/// the engine records, so a request the engine makes and the same request
/// made by any other client through the proxy have the same key. Every other
/// field that can change the reply goes into `request.extra`.
pub fn from_openai(body: &Value) -> Result<KeyedRequest, RequestError> {
    from_openai_text(body).map_err(RequestError)
}

fn from_openai_text(body: &Value) -> Result<KeyedRequest, String> {
    let obj = body
        .as_object()
        .ok_or("the request body is not a JSON object")?;
    let mut request = VlmRequest::default();
    let mut extra = BTreeMap::new();
    let mut stream = false;
    let mut include_usage = false;
    for (k, v) in obj {
        match k.as_str() {
            "messages" => {}
            "model" => {
                request.model = Some(v.as_str().ok_or("`model` is not a string")?.to_string())
            }
            "temperature" if v.is_number() => request.temperature = v.as_f64(),
            "seed" if v.is_u64() => request.seed = v.as_u64(),
            "max_tokens" | "max_completion_tokens"
                if v.is_u64() && request.max_tokens.is_none() =>
            {
                request.max_tokens = v.as_u64().map(|n| n.min(u64::from(u32::MAX)) as u32)
            }
            "response_format" => match v.get("type").and_then(Value::as_str) {
                Some(t) if v.as_object().is_some_and(|o| o.len() == 1) => {
                    request.response_format = Some(t.to_string())
                }
                Some(t) => {
                    request.response_format = Some(t.to_string());
                    extra.insert(k.clone(), v.clone());
                }
                None => {
                    extra.insert(k.clone(), v.clone());
                }
            },
            "stream" => stream = v.as_bool().unwrap_or(false),
            "stream_options" => {
                include_usage = v
                    .get("include_usage")
                    .and_then(Value::as_bool)
                    .unwrap_or(false)
            }
            k if TRANSPORT_FIELDS.contains(&k) => {}
            // `null` is the same as absent for every OpenAI parameter.
            _ if v.is_null() => {}
            _ => {
                extra.insert(k.clone(), v.clone());
            }
        }
    }
    request.extra = extra;
    let raw_messages = obj
        .get("messages")
        .and_then(Value::as_array)
        .ok_or("the request has no `messages` array")?;
    let mut images: Vec<SentImage> = Vec::new();
    let mut messages = Vec::with_capacity(raw_messages.len());
    for (i, m) in raw_messages.iter().enumerate() {
        messages
            .push(message_from_openai(m, &mut images).map_err(|e| format!("messages[{i}]: {e}"))?);
    }
    let key = cache_key(&request, &messages);
    Ok(KeyedRequest {
        request,
        messages,
        images,
        stream,
        include_usage,
        key,
    })
}

fn message_from_openai(m: &Value, images: &mut Vec<SentImage>) -> Result<ChatMessage, String> {
    let obj = m.as_object().ok_or("not a JSON object")?;
    let role = match obj.get("role").and_then(Value::as_str) {
        Some("system") | Some("developer") => ChatRole::System,
        Some("user") => ChatRole::User,
        Some("assistant") => ChatRole::Assistant,
        Some("tool") | Some("function") => ChatRole::Tool,
        Some(r) => return Err(format!("unknown role {r:?}")),
        None => return Err("no `role`".into()),
    };
    let mut content = Vec::new();
    match obj.get("content") {
        None | Some(Value::Null) => {}
        Some(Value::String(s)) => content.push(ContentPart::Text { text: s.clone() }),
        Some(Value::Array(parts)) => {
            for (j, p) in parts.iter().enumerate() {
                content
                    .push(part_from_openai(p, images).map_err(|e| format!("content[{j}]: {e}"))?);
            }
        }
        Some(_) => return Err("`content` is neither a string nor a list of parts".into()),
    }
    let mut extra = BTreeMap::new();
    for (k, v) in obj {
        if k != "role" && k != "content" && !v.is_null() {
            extra.insert(k.clone(), v.clone());
        }
    }
    // `developer` is the newer name of `system`: keep the name that was sent.
    if obj.get("role").and_then(Value::as_str) == Some("developer") {
        extra.insert("role".into(), Value::String("developer".into()));
    }
    Ok(ChatMessage {
        role,
        content,
        extra,
    })
}

fn part_from_openai(p: &Value, images: &mut Vec<SentImage>) -> Result<ContentPart, String> {
    match p.get("type").and_then(Value::as_str) {
        Some("text") => Ok(ContentPart::Text {
            text: p
                .get("text")
                .and_then(Value::as_str)
                .ok_or("a text part without `text`")?
                .to_string(),
        }),
        Some("image_url") => {
            let url = p
                .get("image_url")
                .and_then(|u| u.get("url").or(Some(u)))
                .and_then(Value::as_str)
                .ok_or("an image part without `image_url.url`")?;
            let image = image_from_url(url)?;
            let part = ContentPart::ImageUrl {
                image_sha256: image.sha256.clone(),
                media_type: image.media_type.clone(),
            };
            if !images.iter().any(|i| i.sha256 == image.sha256) {
                images.push(image);
            }
            Ok(part)
        }
        Some(t) => Err(format!("unsupported content part type {t:?}")),
        None => Err("a content part without `type`".into()),
    }
}

/// A `data:` URL is decoded and keyed by its bytes; any other URL (the
/// server fetches it) is keyed by the URL text, with media type `text/uri-list`.
fn image_from_url(url: &str) -> Result<SentImage, String> {
    if let Some(rest) = url.strip_prefix("data:") {
        let (meta, data) = rest.split_once(',').ok_or("a data URL without a comma")?;
        let media_type = meta
            .strip_suffix(";base64")
            .ok_or("a data URL that is not base64")?;
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(data.trim())
            .map_err(|e| format!("a data URL whose base64 does not decode: {e}"))?;
        Ok(SentImage {
            sha256: sha256_hex(&bytes),
            media_type: if media_type.is_empty() {
                "application/octet-stream".into()
            } else {
                media_type.to_string()
            },
            data: bytes,
        })
    } else {
        Ok(SentImage {
            sha256: sha256_hex(url.as_bytes()),
            media_type: "text/uri-list".into(),
            data: url.as_bytes().to_vec(),
        })
    }
}

/// The OpenAI `messages` array of recorded messages: each image part becomes
/// the data URL of the image whose hash it names (`images`), or of `fallback`
/// (the step's camera image) when it is not among them.
pub fn openai_messages(messages: &[ChatMessage], images: &[SentImage], fallback: &[u8]) -> Value {
    let b64 = &base64::engine::general_purpose::STANDARD;
    Value::Array(
        messages
            .iter()
            .map(|m| {
                let mut out = Map::new();
                let role = match m.role {
                    ChatRole::System => "system",
                    ChatRole::User => "user",
                    ChatRole::Assistant => "assistant",
                    ChatRole::Tool => "tool",
                };
                out.insert("role".into(), role.into());
                let content: Vec<Value> = m
                    .content
                    .iter()
                    .map(|p| match p {
                        ContentPart::Text { text } => json!({"type": "text", "text": text}),
                        ContentPart::ImageUrl {
                            image_sha256,
                            media_type,
                        } => {
                            let url = match images.iter().find(|i| &i.sha256 == image_sha256) {
                                Some(i) if i.media_type == "text/uri-list" => {
                                    String::from_utf8_lossy(&i.data).into_owned()
                                }
                                Some(i) => {
                                    format!("data:{};base64,{}", i.media_type, b64.encode(&i.data))
                                }
                                None => {
                                    format!("data:{media_type};base64,{}", b64.encode(fallback))
                                }
                            };
                            json!({"type": "image_url", "image_url": {"url": url}})
                        }
                    })
                    .collect();
                out.insert("content".into(), Value::Array(content));
                for (k, v) in &m.extra {
                    out.insert(k.clone(), v.clone());
                }
                Value::Object(out)
            })
            .collect(),
    )
}

/// The OpenAI request body of a recorded request.
pub fn openai_body(
    request: &VlmRequest,
    messages: &[ChatMessage],
    images: &[SentImage],
    fallback: &[u8],
) -> Value {
    let mut b = Map::new();
    for (k, v) in &request.extra {
        b.insert(k.clone(), v.clone());
    }
    if let Some(m) = &request.model {
        b.insert("model".into(), m.clone().into());
    }
    b.insert(
        "messages".into(),
        openai_messages(messages, images, fallback),
    );
    if let Some(t) = request.temperature {
        b.insert("temperature".into(), t.into());
    }
    if let Some(n) = request.max_tokens {
        b.insert("max_tokens".into(), n.into());
    }
    if let Some(s) = request.seed {
        b.insert("seed".into(), s.into());
    }
    if let Some(f) = &request.response_format {
        b.entry("response_format")
            .or_insert_with(|| json!({"type": f}));
    }
    Value::Object(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn engine_request() -> (VlmRequest, Vec<ChatMessage>) {
        let png = b"\x89PNG fake image".to_vec();
        let request = VlmRequest {
            endpoint: Some("http://localhost:8000".into()),
            model: Some("Qwen/Qwen3-VL-32B-Instruct".into()),
            temperature: Some(0.0),
            seed: Some(0),
            max_tokens: Some(512),
            response_format: Some("json_object".into()),
            extra: BTreeMap::new(),
        };
        let messages = vec![
            ChatMessage::new(
                ChatRole::System,
                vec![ContentPart::Text {
                    text: "You plan grasps.".into(),
                }],
            ),
            ChatMessage::new(
                ChatRole::User,
                vec![
                    ContentPart::ImageUrl {
                        image_sha256: sha256_hex(&png),
                        media_type: "image/png".into(),
                    },
                    ContentPart::Text {
                        text: "next?".into(),
                    },
                ],
            ),
        ];
        (request, messages)
    }

    #[test]
    fn the_body_the_engine_sends_has_the_engine_key() {
        let (request, messages) = engine_request();
        let png = b"\x89PNG fake image".to_vec();
        let mut body = openai_body(&request, &messages, &[], &png);
        body["stream"] = true.into();
        let keyed = from_openai(&body).unwrap();
        assert_eq!(keyed.key, cache_key(&request, &messages));
        assert_eq!(keyed.messages, messages);
        assert!(keyed.stream);
        assert_eq!(keyed.images.len(), 1);
        assert_eq!(keyed.images[0].data, png);
    }

    #[test]
    fn other_parameters_change_the_key_and_transport_ones_do_not() {
        let (request, messages) = engine_request();
        let body = openai_body(&request, &messages, &[], b"png");
        let base = from_openai(&body).unwrap().key;
        let mut b = body.clone();
        b["top_p"] = 0.9.into();
        assert_ne!(from_openai(&b).unwrap().key, base);
        let mut b = body.clone();
        b["stream"] = true.into();
        b["stream_options"] = json!({"include_usage": true});
        b["user"] = "someone".into();
        assert_eq!(from_openai(&b).unwrap().key, base);
        let mut b = body;
        b["messages"][1]["content"][1]["text"] = "other".into();
        assert_ne!(from_openai(&b).unwrap().key, base);
    }

    #[test]
    fn string_content_and_tool_messages_are_read() {
        let body = json!({
            "model": "m",
            "messages": [
                {"role": "user", "content": "hello"},
                {"role": "assistant", "content": null, "tool_calls": [{"id": "c1", "type": "function", "function": {"name": "grasp", "arguments": "{}"}}]},
                {"role": "tool", "tool_call_id": "c1", "content": "ok"},
                {"role": "user", "content": [{"type": "image_url", "image_url": {"url": "https://example.org/a.png"}}]}
            ]
        });
        let k = from_openai(&body).unwrap();
        assert_eq!(k.messages.len(), 4);
        assert_eq!(k.messages[2].role, ChatRole::Tool);
        assert!(k.messages[1].extra.contains_key("tool_calls"));
        assert_eq!(k.images[0].media_type, "text/uri-list");
        let back = openai_messages(&k.messages, &k.images, b"");
        assert_eq!(
            back[3]["content"][0]["image_url"]["url"],
            "https://example.org/a.png"
        );
    }

    #[test]
    fn bad_bodies_say_what_is_wrong() {
        assert!(from_openai(&json!([1]))
            .unwrap_err()
            .0
            .contains("not a JSON object"));
        assert!(from_openai(&json!({"model": "m"}))
            .unwrap_err()
            .0
            .contains("messages"));
        let e = from_openai(&json!({"messages": [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": "data:image/png;base64,%%%"}}]}]}))
            .unwrap_err();
        assert!(e.0.starts_with("messages[0]: content[0]:"), "{e}");
    }

    #[test]
    fn the_key_of_a_known_request_is_stable() {
        // A test vector for writers in other languages (docs/FORMAT.md).
        let request = VlmRequest {
            model: Some("m".into()),
            temperature: Some(0.0),
            ..Default::default()
        };
        let messages = vec![ChatMessage::new(
            ChatRole::User,
            vec![ContentPart::Text { text: "hi".into() }],
        )];
        let json = serde_json::to_string(&(
            VlmRequest {
                endpoint: None,
                ..request.clone()
            },
            &messages,
        ))
        .unwrap();
        assert_eq!(
            json,
            r#"[{"model":"m","temperature":0.0},[{"role":"user","content":[{"type":"text","text":"hi"}]}]]"#
        );
        assert_eq!(cache_key(&request, &messages), sha256_hex(json.as_bytes()));
        assert_eq!(
            cache_key(&request, &messages),
            "726eacac09610c2a4a13ca2434283c77e703a56a6d54ec635cd3f0837238e19c"
        );
    }
}

/// Why an OpenAI chat-completions body cannot be keyed: the field at fault and the problem.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct RequestError(pub String);
